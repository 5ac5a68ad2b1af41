"""What a run writes for people to look at: contact sheets, preview videos, the HTML gallery."""
