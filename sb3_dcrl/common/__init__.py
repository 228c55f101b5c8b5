"""Parts shared by both DCRL algorithms (DESIGN.md §2)."""
