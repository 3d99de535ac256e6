"""The Python API end to end: estimate_depth on a generated burst; the configurations; the package's import."""

import os
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

from burstdepth import PipelineConfig, estimate_depth
from burstdepth.depth.baselines.plane_sweep import PlaneSweepConfig
from burstdepth.depth.initial import InitialDepthConfig
from burstdepth.depth.median_filter import MedianConfig
from burstdepth.depth.refine import RefineConfig
from burstdepth.evaluation import depth_errors
from burstdepth.motion.bundle_adjust import BundleAdjustConfig
from burstdepth.motion.track import TrackConfig
from burstdepth.nets import DataConfig
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.photo.align import AlignConfig
from burstdepth.pipeline import disagreeing_share, untracked_pixels
from burstdepth.synth import generate_burst


def _wild_network(x: torch.Tensor) -> torch.Tensor:
    """A 'network' whose residuals are 3 px of noise: every frame disagrees with every other."""
    generator = torch.Generator().manual_seed(0)
    return 3.0 * torch.randn((x.shape[0], 2, x.shape[2], x.shape[3]), generator=generator)


@pytest.fixture(scope="module")
def burst(bracketed_burst):
    return bracketed_burst.to_burst()


def test_propagation_and_dmvs_share_the_cameras_and_the_initial_depth(bracketed_burst, burst):
    propagated = estimate_depth(burst, method="propagation")
    refined = estimate_depth(burst, method="dmvs")
    assert propagated.confidence is None and refined.confidence is not None
    np.testing.assert_array_equal(propagated.inverse_depth, refined.initial.inverse_depth)
    assert list(refined.timings_s)[-2:] == ["derotate", "refine"] and refined.warnings == ()
    for result in (propagated, refined):
        assert depth_errors(depth_from_inverse_depth(result.inverse_depth), bracketed_burst.depth).bad_pixel_rate < 0.3


def test_the_default_photometric_depth_of_a_noisy_bracket_is_trusted():
    """At noise 0.05 every pixel's cost curve is shallow, yet the aggregated depth is right: its confidence must not
    call it unreliable (with the confidence's earlier scale, 8 % of these pixels reached 0.3 and it did)."""
    synthetic = generate_burst(seed=12, n_frames=12, width=320, height=240, sigma=0.05, bracketed=True)
    result = estimate_depth(synthetic.to_burst())
    assert result.method == "photometric" and result.warnings == () and result.reliable
    assert depth_errors(depth_from_inverse_depth(result.inverse_depth), synthetic.depth).bad_pixel_rate < 0.08
    assert np.mean(result.confidence >= 0.3) > 0.6


def test_a_depth_map_that_no_frame_supports_is_flagged(burst):
    result = estimate_depth(burst, method="dmvs", predictor=_wild_network)
    assert np.mean(result.confidence >= 0.3) < 0.2
    assert len(result.warnings) == 1 and "unreliable almost everywhere" in result.warnings[0]


@pytest.fixture(scope="module")
def untracked_wall():
    """A weakly textured far wall behind near objects: the tracks miss the wall, and neither the propagation nor
    the frames read it."""
    return generate_burst(seed=3, n_frames=12, width=320, height=240, sigma=0.02, scene_kind="far_wall",
                          lens_blur_px=0.6)


@pytest.mark.parametrize("method", ["dmvs", "photometric", "propagation"])
def test_a_depth_the_tracks_do_not_measure_is_flagged(untracked_wall, method):
    """No tracked point comes near most of the wall: the result says it cannot be trusted there and its confidence
    there is low, whatever the network's frames agreed on; the photometric depth also parts from the tracks'."""
    result = estimate_depth(untracked_wall.to_burst(), method=method)
    assert depth_errors(depth_from_inverse_depth(result.inverse_depth), untracked_wall.depth).bad_pixel_rate > 0.4
    assert not result.reliable and any("do not measure the depth" in warning for warning in result.warnings)
    untracked = untracked_pixels(result)
    assert untracked.mean() > 0.25
    if result.confidence is not None:
        assert result.confidence[untracked].max() <= 0.1
    assert any("uncertain over" in warning for warning in result.warnings) == (method == "photometric")


def test_the_reliability_measures_read_a_result_upsampled_from_its_working_resolution(untracked_wall):
    """The sparse points and the propagated depth stay at the working resolution; the measures of the final depth
    bring them to its own and find what the pipeline's check found there."""
    result = estimate_depth(untracked_wall.to_burst(), PipelineConfig(working_long_side=200), method="photometric")
    assert result.working_size == (200, 150)
    untracked = untracked_pixels(result)
    assert untracked.shape == result.inverse_depth.shape
    said = " ".join(result.warnings)
    untracked_said, apart_said = (float(re.search(pattern, said).group(1))
                                  for pattern in (r"do not measure the depth of (\d+) %", r"uncertain over (\d+) %"))
    assert abs(100 * untracked.mean() - untracked_said) < 3
    assert abs(100 * disagreeing_share(result) - apart_said) < 5


@pytest.mark.parametrize("method", ["photometric", "propagation"])
def test_a_depth_the_tracks_measure_is_not_flagged(bracketed_burst, burst, method):
    result = estimate_depth(burst, method=method)
    assert depth_errors(depth_from_inverse_depth(result.inverse_depth), bracketed_burst.depth).bad_pixel_rate < 0.15
    assert not any("do not measure" in warning or "uncertain over" in warning for warning in result.warnings)


def test_an_unknown_method_is_refused(burst):
    with pytest.raises(ValueError, match="unknown method"):
        estimate_depth(burst, method="magic")


@pytest.mark.parametrize("make, message", [
    (lambda: TrackConfig(equalization="none"), "equalization"),
    (lambda: TrackConfig(consistency_window_px=1), "consistency check"),
    (lambda: BundleAdjustConfig(rotation_model="quaternion"), "rotation model"),
    (lambda: BundleAdjustConfig(outlier_rounds=-1), "outlier_rounds"),
    (lambda: InitialDepthConfig(max_disagreement=-0.1), "max_disagreement"),
    (lambda: MedianConfig(iterations=-1), "iterations"),
    (lambda: RefineConfig(max_frames=0), "max_frames"),
    (lambda: AlignConfig(occlusion_tolerance=-0.01), "occlusion_tolerance"),
    (lambda: PlaneSweepConfig(range_percentile=60.0), "percentile"),
    (lambda: PipelineConfig(calibrate="lens"), "calibration"),
    (lambda: PipelineConfig(working_long_side=0), "working size"),
    (lambda: PipelineConfig(merge="median"), "merge method"),
    (lambda: DataConfig(zoom=(2.0, 1.0)), "zoom"),
    (lambda: DataConfig(wrong_patch_probability=1.5), "probability"),
])
def test_configurations_refuse_values_out_of_range(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_importing_the_package_leaves_torch_for_the_command_to_load(tmp_path):
    """Neither import burstdepth nor the command line loads torch (the network and the photographs' merge do, when
    they run), so the command's entry point has set OpenMP's wait policy before torch can load."""
    code = ("import os, sys; import burstdepth.__main__ as entry; before = 'torch' in sys.modules; "
            "sys.argv = ['burstdepth', '--version']\n"
            "try:\n    entry.main()\nexcept SystemExit:\n    pass\n"
            "print(before, 'torch' in sys.modules, os.environ.get('OMP_WAIT_POLICY'))")
    environment = {key: value for key, value in os.environ.items() if key != "OMP_WAIT_POLICY"}
    completed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=environment,
                               cwd=tmp_path, timeout=120)
    assert completed.stdout.splitlines()[-1].split() == ["False", "False", "PASSIVE"], completed.stderr
