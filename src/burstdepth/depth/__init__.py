"""Dense depth of the reference view (paper Sec. 2.2).

In pipeline order: the sparse points (``samples``: grid pixels triangulated with the cameras; ``point_filters``:
points that straddle a depth edge; ``initial``: tracks and samples together), ``propagation`` (colour-guided,
closed form), ``median_filter`` (steps onto colour edges), ``derotate``, ``refine`` (the residual-flow network);
``upsample`` brings a working-resolution depth back to large frames. ``baselines`` holds the plane sweep of Ha
et al. 2016.
"""
