"""The internals of floorcal.corners.detect_grid, one module per stage (docs/detection.md).

image -> seeds (candidates, line families) -> growth (refine, arms, corner_tests) ->
refinement of the final lattice -> parquet edges -> consistency -> corners.GridCorners.
"""

# Smallest image side accepted: a 3 x 3 patch of resolvable corners needs at least this.
MIN_IMAGE_SIDE_PX = 16
# Smallest lattice floorcal reports as a grid: fewer corners, or fewer rows or columns,
# fit too many false lattices of texture to be trusted.
MIN_CORNERS = 12
MIN_LINES = 3
