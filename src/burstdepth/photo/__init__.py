"""Photographs from the burst and its depth (paper Sec. 2.3).

In pipeline order: ``align`` (every frame warped into the reference view with the depth and its pose),
``merge`` (exposure normalisation, denoising, exposure fusion, radiance), ``effects`` (refocus, stylisation).
"""

MERGE_METHODS = ("pixels", "tiles")  # merge.merge: per pixel, or Wiener-weighted tiles (here: no torch to import)
