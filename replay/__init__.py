"""Reading recordings back (rebuild policies, re-check splits)."""
