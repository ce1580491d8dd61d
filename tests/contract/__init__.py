"""The driver contract suite."""
