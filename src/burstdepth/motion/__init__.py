"""Camera motion and sparse structure, structure from small motion (paper Sec. 2.1).

In pipeline order: ``track`` (Harris corners, KLT into every frame), ``calibrate`` (the focal length from the
tracks, when it is not given), ``bundle_adjust`` (poses and the tracks' inverse depths).
"""
