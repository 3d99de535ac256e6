"""Photographs from the burst and its depth (paper Sec. 2.3).

In pipeline order: ``align`` (every frame warped into the reference view with the depth and its pose),
``merge`` (exposure normalisation, denoising, exposure fusion, radiance), ``effects`` (refocus, stylisation).
"""

# merge.merge's methods: per pixel, or Wiener-weighted tiles (here, so that the command line lists them without
# importing the merge)
MERGE_METHODS = ("pixels", "tiles")
