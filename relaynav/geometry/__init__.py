"""Camera model, rotations, collineations and two-view geometry (pure numpy)."""
