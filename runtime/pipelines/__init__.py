"""The user-facing jobs, each a sequence of numbered steps: decompose, render, relight, edit."""
