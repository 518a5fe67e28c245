"""Test-time calibration of a new camera in ``reconstruct``, and the identifiability report.

The networks are stand-ins with exact geometry (the GT depth of each frame; the true motion
in image units, what a pose net trained on the video's flow predicts), behind a
:class:`SfMLitModule` with a learnable camera, so what is tested is the reconstruction's
calibration path itself: a model whose camera learned a focal length 30 % off this video's
(a new endoscope) must find this video's focal length, report how well the video determines
it, and say so when it does not (a video of pure forward motion).
"""

from __future__ import annotations

import json
import logging

import pytest
import torch
from calibration_oracles import GroundTruthDepth, ObservedMotion, render_clean
from conftest import write_video

from endosfm3d.calibration import TEST_TIME_UNEXPLAINED_FRACTION
from endosfm3d.lit_module import SfMLitModule
from endosfm3d.losses import Objective, PhotometricReprojection
from endosfm3d.models.camera import PinholeCamera
from endosfm3d.recon import (
    FrameSource,
    NetworkPredictor,
    ReconstructOptions,
    check_options,
    reconstruct,
)


def _video(tmp_path_factory, motion: str):
    sequence = render_clean("colon", motion, seed=12)
    # what the stand-in nets see is the decoded video, not the render
    path = write_video(tmp_path_factory.mktemp(motion) / f"{motion}.mp4", sequence.images)
    source = FrameSource(path)
    sequence.images = torch.stack([source[i] for i in range(len(source))])
    return sequence, path


def _model(sequence, camera_focal: float) -> SfMLitModule:
    """Stand-in nets with a learnable camera that learned ``camera_focal`` (f / W)."""
    return SfMLitModule(
        GroundTruthDepth(sequence),
        ObservedMotion(sequence, reference_focal=camera_focal),
        intrinsics="global",
        camera=PinholeCamera(initial_focal=camera_focal),
        objective=Objective({"photometric": PhotometricReprojection()}),
        frame_ids=(0, -3, -1, 1, 3),
    )


def _options(**kwargs) -> ReconstructOptions:
    return ReconstructOptions(
        progress=False, device="cpu", mask="none", consistency_views=0, **kwargs
    )


def test_reconstruct_calibrates_a_camera_30_percent_off_and_reports_its_uncertainty(
    tmp_path_factory, tmp_path, caplog
):
    sequence, path = _video(tmp_path_factory, "rotating")
    true = float(sequence.intrinsics[0, 0, 0])
    learned = 0.7 * true / 80
    predictor = NetworkPredictor(_model(sequence, learned))
    with caplog.at_level(logging.INFO, logger="endosfm3d.recon.pipeline"):
        summary = reconstruct(FrameSource(path), predictor, tmp_path / "out", _options())
    intrinsics = json.loads((tmp_path / "out" / "intrinsics.json").read_text())
    assert intrinsics["source"] == "calibrated"
    assert intrinsics["calibration"]["initial_focal"] == pytest.approx(learned * 80)
    # fitted, by default, without the pixels no focal explains, and recorded so
    assert intrinsics["calibration"]["unexplained_fraction"] == TEST_TIME_UNEXPLAINED_FRACTION
    # a looser bound than the benchmark's 2 %: 16 decoded 64x80 frames
    assert intrinsics["K"]["fx"] == pytest.approx(true, rel=0.03)
    report = intrinsics["identifiability"]
    assert report["determined"] and report["focal_tolerance"] < 25
    assert summary["identifiability"]["focal_tolerance_percent"] == pytest.approx(
        report["focal_tolerance"]
    )
    assert "focal length determined to about" in caplog.text
    # the fit served this video only: the model's camera is the learned one again, so the
    # next video reconstructed with this predictor starts from the trained model
    assert float(predictor.model.camera.log_focal.detach().exp().mean()) == pytest.approx(learned)
    assert float(predictor.camera_intrinsics(64, 80)[0, 0]) == pytest.approx(learned * 80)


def test_the_predictor_s_model_comes_back_as_it_went_in_after_calibration_and_refinement():
    """``NetworkPredictor.restoring``: the camera (parameters and zoom table) always, the
    refined weights when asked, each to its value on entry, also after an error."""
    sequence = render_clean("colon", "rotating", seed=12, frames=4)
    model = _model(sequence, 0.7)
    model.camera = PinholeCamera(initial_focal=0.7, zoom_frames=4)
    weight = torch.nn.Parameter(torch.ones(3))
    model.pose.extra = torch.nn.ParameterList([weight])  # a trainable pose-net weight
    predictor = NetworkPredictor(model)
    camera = predictor.model.camera
    before = [t.detach().clone() for t in (camera.log_focal, camera.frame_log_zoom, weight)]
    with pytest.raises(RuntimeError, match="mid-video"):
        with predictor.restoring(refine=True):
            with torch.no_grad():
                camera.log_focal.fill_(0.1)
                camera.frame_log_zoom.fill_(0.2)
                weight.mul_(5.0)
            raise RuntimeError("mid-video")
    after = (camera.log_focal, camera.frame_log_zoom, weight)
    for value, saved in zip(after, before, strict=True):
        torch.testing.assert_close(value, saved, rtol=0, atol=0)
    # without refinement the weights are the caller's to keep
    with predictor.restoring(refine=False), torch.no_grad():
        camera.log_focal.fill_(0.1)
        weight.mul_(5.0)
    torch.testing.assert_close(camera.log_focal, before[0], rtol=0, atol=0)
    torch.testing.assert_close(weight.detach(), before[2] * 5.0)


def test_reconstruct_says_when_the_video_does_not_determine_the_focal_length(
    tmp_path_factory, tmp_path, caplog
):
    sequence, path = _video(tmp_path_factory, "forward")
    predictor = NetworkPredictor(_model(sequence, float(sequence.intrinsics[0, 0, 0]) / 80))
    with caplog.at_level(logging.WARNING, logger="endosfm3d.recon.pipeline"):
        summary = reconstruct(FrameSource(path), predictor, tmp_path / "out", _options())
    intrinsics = json.loads((tmp_path / "out" / "intrinsics.json").read_text())
    assert not intrinsics["identifiability"]["determined"]
    assert not summary["identifiability"]["determined"]
    assert "NOT determined" in summary["identifiability"]["message"]
    assert "NOT determined" in caplog.text and "prior" in caplog.text


@pytest.fixture(scope="module")
def forward_video(tmp_path_factory):
    return _video(tmp_path_factory, "forward")


@pytest.mark.parametrize("undetermined", ["keep", "use"])
def test_an_undetermined_fit_is_recorded_and_used_only_when_asked(
    forward_video, tmp_path, caplog, undetermined
):
    """On pure forward motion the fit is no measurement: by default the reconstruction keeps
    the model's camera (its focal 10 % off here, the fit wherever it went) and says so;
    calibration_undetermined=use takes the fit."""
    sequence, path = forward_video
    learned = 1.1 * float(sequence.intrinsics[0, 0, 0]) / 80
    predictor = NetworkPredictor(_model(sequence, learned))
    options = _options(calibration_undetermined=undetermined)
    with caplog.at_level(logging.WARNING, logger="endosfm3d.recon.pipeline"):
        summary = reconstruct(FrameSource(path), predictor, tmp_path / "out", options)
    intrinsics = json.loads((tmp_path / "out" / "intrinsics.json").read_text())
    assert not intrinsics["identifiability"]["determined"]
    fit = intrinsics["calibration"]["K"]["fx"]
    assert fit != pytest.approx(learned * 80, rel=1e-3)
    if undetermined == "keep":
        assert intrinsics["source"] == "model camera (calibration not determined)"
        assert intrinsics["K"]["fx"] == pytest.approx(learned * 80, rel=1e-5)
        assert not summary["calibration"]["used"]
        assert "keeps the model's camera" in caplog.text
        # the motion was made metric with that camera too
        camera_focal = float(predictor.model.camera.log_focal.exp()) * 80
        assert camera_focal == pytest.approx(learned * 80, rel=1e-6)
    else:
        assert intrinsics["source"] == "calibrated"
        assert intrinsics["K"]["fx"] == pytest.approx(fit, rel=1e-5)
        assert summary["calibration"]["used"]


def test_without_calibration_the_model_s_own_camera_is_the_reconstruction_s(
    forward_video, tmp_path
):
    sequence, path = forward_video
    learned = 0.9 * float(sequence.intrinsics[0, 0, 0]) / 80
    predictor = NetworkPredictor(_model(sequence, learned))
    reconstruct(FrameSource(path), predictor, tmp_path / "out", _options(calibrate=False))
    intrinsics = json.loads((tmp_path / "out" / "intrinsics.json").read_text())
    assert intrinsics["source"] == "model camera"
    assert intrinsics["K"]["fx"] == pytest.approx(learned * 80, rel=1e-5)
    assert intrinsics["K"]["cx"] == pytest.approx(40.0)


@pytest.mark.parametrize(
    "bad, message",
    [
        (
            {"calibration_undetermined": "always"},
            r"calibration_undetermined='always'; expected one of",
        ),
        ({"calibration_zoom_knots": 1}, r"calibration_zoom_knots=1; expected 0"),
        ({"calibration_gaps": [0, 3]}, r"calibration_gaps=.*expected null"),
        ({"calibration_gaps": []}, r"calibration_gaps=.*expected null"),
        ({"calibration_gaps": [1.5]}, r"calibration_gaps=.*expected null"),
        (
            {"calibration_unexplained_fraction": 1.0},
            r"calibration_unexplained_fraction=1\.0: expected",
        ),
        (
            {"calibration_refine_motion": "false"},
            r"calibration_refine_motion='false'; expected true or false",
        ),
        ({"calibration_passes": 0}, r"calibration_passes=0; expected an integer of at least 1"),
    ],
)
def test_a_bad_calibration_option_is_refused_with_its_name_before_any_work(
    forward_video, tmp_path, bad, message
):
    sequence, path = forward_video
    predictor = NetworkPredictor(_model(sequence, 0.8))
    with pytest.raises(ValueError, match=message):
        reconstruct(FrameSource(path), predictor, tmp_path / "out", _options(**bad))
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("refine", [False, True])
def test_reconstruct_passes_its_calibration_options_to_the_fit(
    forward_video, tmp_path, monkeypatch, refine
):
    from endosfm3d.calibration import MOTION_REFINEMENT

    sequence, path = forward_video
    predictor = NetworkPredictor(_model(sequence, 0.8))
    received = {}

    def recording_calibrate(frames, initial_focal, **fit_options):
        received.update(fit_options, initial_focal=initial_focal)
        raise RuntimeError("recorded")

    monkeypatch.setattr(predictor, "calibrate", recording_calibrate)
    options = _options(
        calibration_refine_motion=refine,
        calibration_unexplained_fraction=0.3,
        calibration_gaps=[1, 3],
        calibration_compose_motion=True,
        calibration_passes=2,
    )
    with pytest.raises(RuntimeError, match="recorded"):
        reconstruct(FrameSource(path), predictor, tmp_path / "out", options)
    assert received["refinement"] is (MOTION_REFINEMENT if refine else None)
    assert received["unexplained_fraction"] == 0.3 and received["compose_motion"] is True
    assert list(received["gaps"]) == [1, 3] and received["initial_focal"] == "learned"
    assert received["passes"] == 2
    assert not (tmp_path / "out").exists()  # nothing left of the failed reconstruction


def test_reconstruct_fits_a_zooming_video_s_focal_per_frame_with_zoom_knots(
    tmp_path_factory, tmp_path
):
    """The stand-in pose net has no zoom head: without a fitted profile every frame gets the
    same focal; with ``calibration_zoom_knots`` the recorded per-frame focal follows the
    zoom."""
    sequence = render_clean("colon", "default", seed=3, intrinsics="zoom", supersampling=3)
    path = write_video(tmp_path_factory.mktemp("zoom") / "zoom.mp4", sequence.images)
    source = FrameSource(path)
    sequence.images = torch.stack([source[i] for i in range(len(source))])
    true = sequence.intrinsics[:, 0, 0].double()
    per_frame = {}
    for knots in (0, 4):
        predictor = NetworkPredictor(_model(sequence, 0.8 * float(true.mean()) / 80))
        out = tmp_path / f"knots{knots}"
        reconstruct(source, predictor, out, _options(calibration_zoom_knots=knots))
        calibration = json.loads((out / "intrinsics.json").read_text())["calibration"]
        per_frame[knots] = torch.tensor(calibration["focal_per_frame_input_px"]).double()
    assert bool((per_frame[0] == per_frame[0][0]).all())
    r = float(torch.corrcoef(torch.stack([per_frame[4], true]))[0, 1])
    assert r > 0.9, r


def _png_video(folder, sequence):
    """The sequence's frames as a PNG folder (lossless); the stand-in nets see them as read."""
    import cv2

    folder.mkdir(parents=True)
    for i, image in enumerate(sequence.images):
        rgb = (image.permute(1, 2, 0).clamp(0, 1) * 255).round().byte().numpy()
        cv2.imwrite(str(folder / f"{i:06d}.png"), rgb[..., ::-1].copy())
    source = FrameSource(folder, fps=10.0)
    sequence.images = torch.stack([source[i] for i in range(len(source))])
    return source


def test_the_colmap_check_records_colmap_s_focal_beside_the_one_used(tmp_path, caplog):
    """COLMAP on the same frames at their size finds the true focal; the model's camera,
    30 % off and not calibrated here, is reported as that far from it, with a warning."""
    pytest.importorskip("pycolmap", reason='the COLMAP check needs pip install -e ".[colmap]"')
    sequence = render_clean("colon", "default", seed=12, frames=24, size=(128, 160))
    source = _png_video(tmp_path / "frames", sequence)
    true = float(sequence.intrinsics[0, 0, 0])
    learned = 0.7 * true / 160
    predictor = NetworkPredictor(_model(sequence, learned))
    options = _options(calibrate=False, colmap_check=True)
    with caplog.at_level(logging.INFO, logger="endosfm3d.recon.pipeline"):
        summary = reconstruct(source, predictor, tmp_path / "out", options)
    colmap = json.loads((tmp_path / "out" / "intrinsics.json").read_text())["colmap"]
    assert colmap == summary["colmap"]
    assert colmap["num_frames"] == 24 and colmap["registered"] >= 12
    assert colmap["fx"] == pytest.approx(true, rel=0.05)
    # it started where the reconstruction did: the model's camera
    assert colmap["initial_focal"] == pytest.approx(learned * 160, rel=1e-5)
    assert colmap["used_fx"] == pytest.approx(learned * 160, rel=1e-5)
    assert colmap["difference_percent"] == pytest.approx(
        100 * (colmap["used_fx"] / colmap["fx"] - 1)
    )
    assert colmap["difference_percent"] < -25 and not colmap["within_tolerance"]
    assert colmap["reconstruction_determined"]  # the stand-ins' exact geometry rotates
    assert "more than the report's tolerance" in caplog.text
    assert f"K=[{colmap['fx']:.2f},{colmap['fx']:.2f},80,64]" in caplog.text


def test_the_colmap_check_without_pycolmap_is_refused_before_any_work(
    forward_video, tmp_path, monkeypatch
):
    import endosfm3d.baselines.colmap as colmap_module

    def missing():
        raise ImportError("the COLMAP baseline needs pycolmap")

    monkeypatch.setattr(colmap_module, "import_pycolmap", missing)
    sequence, path = forward_video
    predictor = NetworkPredictor(_model(sequence, 0.8))
    with pytest.raises(ImportError, match="colmap_check=true: the COLMAP baseline needs pycolmap"):
        reconstruct(FrameSource(path), predictor, tmp_path / "out", _options(colmap_check=True))
    assert not (tmp_path / "out").exists()


def test_reconstruct_calibrates_on_feature_tracks_when_asked(tmp_path, caplog):
    """calibration_method=tracks: the bundle adjustment over the video's tracks, started from
    the model's depth, gives the focal within 2 % and within its own tolerance, the aspect
    fitted with it (the default); its verdict decides that the fit is used. (24 frames from
    0.75x: measured fx +1.45 %, fy +0.66 % at a tolerance of 2.6 %; with square pixels held
    (calibration_fit_aspect=false) fx +0.48 % at 2.3 %, and +8.0 % before the affine tracks,
    README "Affine tracks" and "The aspect".)"""
    sequence = render_clean("colon", "rotating", seed=12, frames=24, size=(128, 160))
    source = _png_video(tmp_path / "frames", sequence)
    true = float(sequence.intrinsics[0, 0, 0])
    learned = 0.75 * true / 160
    predictor = NetworkPredictor(_model(sequence, learned))
    options = _options(calibration_method="tracks")
    with caplog.at_level(logging.INFO, logger="endosfm3d.recon.pipeline"):
        summary = reconstruct(source, predictor, tmp_path / "out", options)
    intrinsics = json.loads((tmp_path / "out" / "intrinsics.json").read_text())
    calibration = intrinsics["calibration"]
    assert calibration["method"].startswith("feature tracks") and calibration["aspect_fitted"]
    assert summary["calibration"]["method"] == "tracks" and summary["calibration"]["used"]
    assert calibration["initial_focal"] == pytest.approx(learned * 160, rel=1e-5)
    assert calibration["determined"] and intrinsics["source"] == "calibrated"
    assert intrinsics["K"]["fx"] == pytest.approx(calibration["focal"], rel=1e-5)
    assert intrinsics["K"]["fx"] == pytest.approx(true, rel=0.02)
    assert abs(100 * (intrinsics["K"]["fx"] / true - 1)) <= calibration["focal_tolerance"]
    assert "determined by the video's feature tracks" in caplog.text
    # the fit served this video only
    assert float(predictor.model.camera.log_focal.detach().exp().mean()) == pytest.approx(learned)


def test_a_track_fit_of_aspect_and_principal_point_gives_the_camera_its_whole_k(tmp_path):
    """calibration_fit_aspect and calibration_fit_principal_point: the video's K is the fit's,
    all four of its numbers (the renderer's camera is 0.5 % from square pixels), each within
    3 % of the truth and the focal within the fit's tolerance, and the model's camera holds
    that K for the video only. (Measured: fx +2.81 %, fy +1.48 %, cx -1.64 % of W, cy -0.33 %
    of H at a tolerance of 3.4 %; the aspect alone fx +1.45 % at 2.6 %, neither fx +0.48 % at
    2.3 %: more unknowns on 24 frames cost precision, which the tolerance reports.)"""
    sequence = render_clean("colon", "rotating", seed=12, frames=24, size=(128, 160))
    source = _png_video(tmp_path / "frames", sequence)
    true = sequence.intrinsics[0]
    learned = 0.75 * float(true[0, 0]) / 160
    predictor = NetworkPredictor(_model(sequence, learned))
    options = _options(
        calibration_method="tracks",
        calibration_fit_aspect=True,
        calibration_fit_principal_point=True,
    )
    reconstruct(source, predictor, tmp_path / "out", options)
    intrinsics = json.loads((tmp_path / "out" / "intrinsics.json").read_text())
    calibration = intrinsics["calibration"]
    assert calibration["aspect_fitted"] and calibration["principal_point_fitted"]
    assert intrinsics["source"] == "calibrated"
    for key in ("fx", "fy", "cx", "cy"):
        assert intrinsics["K"][key] == pytest.approx(calibration["K"][key], rel=1e-5), key
    assert intrinsics["K"]["fy"] != pytest.approx(intrinsics["K"]["fx"], rel=1e-4)
    assert intrinsics["K"]["fx"] == pytest.approx(float(true[0, 0]), rel=0.03)
    assert (
        abs(100 * (intrinsics["K"]["fx"] / float(true[0, 0]) - 1)) <= calibration["focal_tolerance"]
    )
    assert intrinsics["K"]["fy"] == pytest.approx(float(true[1, 1]), rel=0.03)
    assert intrinsics["K"]["cx"] == pytest.approx(float(true[0, 2]), abs=0.03 * 160)
    assert intrinsics["K"]["cy"] == pytest.approx(float(true[1, 2]), abs=0.03 * 128)
    # undone after the video: the learned square, centred camera
    camera = predictor.model.camera
    assert float(camera.log_focal.exp().mean()) == pytest.approx(learned)
    assert float(camera.log_aspect.abs().max()) == 0.0
    assert float(camera.principal_offset.abs().max()) == 0.0


def test_use_calibration_sets_the_camera_to_the_fit_s_k():
    """The camera's parameters (a geometric-mean focal, a log aspect, offsets of the centre)
    reproduce a non-square, off-centre K at the size it was fitted at, and at another size
    the same K in proportion; a K without positive focal lengths is refused."""
    from types import SimpleNamespace

    from endosfm3d.geometry import make_intrinsics

    sequence = render_clean("colon", "rotating", seed=12, frames=3, size=(32, 40))
    predictor = NetworkPredictor(_model(sequence, 0.8))
    K = make_intrinsics(*(torch.tensor(v) for v in (131.0, 127.5, 83.25, 61.5)))
    predictor.use_calibration(SimpleNamespace(K=K), 128, 160)
    assert torch.allclose(predictor.camera_intrinsics(128, 160), K, atol=1e-4)
    half = K.clone()
    half[:2] /= 2
    assert torch.allclose(predictor.camera_intrinsics(64, 80), half, atol=1e-4)
    flat = K.clone()
    flat[1, 1] = 0.0
    with pytest.raises(ValueError, match="positive focal lengths, got fx=131.0, fy=0.0"):
        predictor.model.camera.set_intrinsics(flat, 128, 160)


def test_aspect_and_principal_point_fits_are_refused_without_the_track_calibration():
    """Asked for with the photometric fit (which holds the model's aspect and centre), either
    is refused with its key; false, and the aspect's default (None: the method's own), pass;
    anything but true, false (or None for the aspect) is refused."""
    for key in ("calibration_fit_aspect", "calibration_fit_principal_point"):
        with pytest.raises(ValueError, match=f"{key}=true applies to calibration_method=tracks"):
            check_options(_options(**{key: True}), (64, 80))
        check_options(_options(**{key: False}), (64, 80))
        with pytest.raises(ValueError, match=f"{key}='yes'; expected true or false"):
            check_options(_options(calibration_method="tracks", **{key: "yes"}), (64, 80))
    check_options(_options(calibration_fit_aspect=None), (64, 80))


def test_the_colmap_check_of_a_track_calibration_uses_the_tracks_verdict(tmp_path):
    pytest.importorskip("pycolmap", reason='the COLMAP check needs pip install -e ".[colmap]"')
    sequence = render_clean("colon", "rotating", seed=12, frames=24, size=(128, 160))
    source = _png_video(tmp_path / "frames", sequence)
    predictor = NetworkPredictor(_model(sequence, 0.75 * float(sequence.intrinsics[0, 0, 0]) / 160))
    options = _options(calibration_method="tracks", colmap_check=True)
    reconstruct(source, predictor, tmp_path / "out", options)
    intrinsics = json.loads((tmp_path / "out" / "intrinsics.json").read_text())
    colmap, tracks = intrinsics["colmap"], intrinsics["calibration"]
    assert colmap["tolerance_percent"] == pytest.approx(tracks["focal_tolerance"])
    assert colmap["tolerance_percent"] != pytest.approx(
        intrinsics["identifiability"]["focal_tolerance"]
    )
    assert colmap["reconstruction_determined"] == tracks["determined"]
    assert colmap["within_tolerance"] == (
        abs(colmap["difference_percent"]) <= tracks["focal_tolerance"]
    )


def test_an_unknown_calibration_method_is_refused_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="calibration_method='bundle'"):
        check_options(_options(calibration_method="bundle"), (64, 80))


def test_a_video_with_too_few_tracks_falls_back_to_the_frame_pairs_and_says_so(
    forward_video, tmp_path, monkeypatch, caplog
):
    """``calibration_method=tracks`` on a video the tracker cannot follow: the frame pairs
    calibrate it instead, the log warns with the file's name, and ``reconstruction.json`` records
    which fit ran and why."""
    from endosfm3d.track_calibration import TooFewTracks

    sequence, path = forward_video
    predictor = NetworkPredictor(_model(sequence, 0.8))
    asked = []

    def no_tracks(frames, *args, **kwargs):
        asked.append(len(frames))
        raise TooFewTracks("only 3 feature tracks of 3 frames or more in 16 frames")

    monkeypatch.setattr(predictor, "calibrate_from_tracks", no_tracks)
    with caplog.at_level(logging.WARNING, logger="endosfm3d.recon.pipeline"):
        summary = reconstruct(
            FrameSource(path), predictor, tmp_path / "out", _options(calibration_method="tracks")
        )
    assert asked == [len(sequence.images)]
    assert summary["calibration"]["method"] == "photometric"
    assert "only 3 feature tracks" in summary["calibration"]["fallback"]
    assert f"{path}: only 3 feature tracks" in caplog.text
    assert "calibrated on its frame pairs instead" in caplog.text
    # the frame pairs' fit is what intrinsics.json holds
    intrinsics = json.loads((tmp_path / "out" / "intrinsics.json").read_text())
    assert intrinsics["calibration"]["method"] == "photometric (frame pairs)"
    # other errors of the tracks are not hidden behind the fallback
    monkeypatch.setattr(
        predictor, "calibrate_from_tracks", lambda *a, **k: (_ for _ in ()).throw(KeyError("x"))
    )
    with pytest.raises(KeyError):
        reconstruct(
            FrameSource(path), predictor, tmp_path / "out2", _options(calibration_method="tracks")
        )
