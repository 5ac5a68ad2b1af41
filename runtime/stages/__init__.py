"""Post-stages of a decomposition: each takes buffers and returns buffers and a record."""
