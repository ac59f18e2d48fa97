"""infer: real-recording style inputs -> joints JSON / CSV / overlays, with clear errors."""

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from cascade_torch.testing.synthetic import synthetic_model
from cascade_torch.runtime.export import export, sample_frames
from cascade_torch.cli.infer import main
from cascade_torch.runtime.infer import Estimator, InferError


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("infer")
    model = synthetic_model(1, 2, 1, n_trees=3, max_depth=6, n_features=32, n_samples=300, seed=11)
    ck = tmp / "m.safetensors"
    model.save(ck)
    ts = tmp / "m.ts"
    export(ck, ts, log=lambda s: None)
    d = sample_frames(model.camera_dict, 3, seed=4).numpy()
    inp = tmp / "in"
    inp.mkdir()
    for i in range(2):  # 16-bit PNG in millimetres, 0 = no reading (as the dataset tools write)
        cv2.imwrite(str(inp / f"frame_{i:03d}.png"), np.where(d[i] < 50, np.round(d[i] * 1000), 0).astype(np.uint16))
    cv2.imwrite(str(inp / "frame_002.png"), np.zeros(d[0].shape, np.uint16))  # blank: nobody there
    np.save(inp / "frame_003.npy", np.where(d[1] < 50, d[1], 0).astype(np.float32))  # float32 metres
    return model, ts, inp, d


def run(args, capsys):
    code = main(args + ["progress=false"])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_infer_writes_json_csv_overlays(setup, tmp_path, capsys):
    model, ts, inp, d = setup
    out = tmp_path / "out"
    code, stdout, err = run([f"model={ts}", f"input={inp}", f"out={out}", "video=true"], capsys)
    assert code == 0, err
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["frames"] == 4 and summary["with_person"] == 3
    doc = json.loads((out / "joints.json").read_text())
    recs = doc["frames"]
    assert [r["person"] for r in recs] == [True, True, False, True]
    assert "joints" not in recs[2]
    assert np.asarray(recs[0]["joints"]).shape == (24, 3) and len(recs[0]["q"]) == 38
    # the float32 metres frame is the PNG frame 1 without millimetre rounding
    assert np.abs(np.asarray(recs[3]["joints"]) - np.asarray(recs[1]["joints"])).max() < 0.05
    rows = list(csv.reader((out / "joints.csv").open()))
    assert rows[0][:4] == ["index", "file", "frame_in_file", "person"] and len(rows[0]) == 4 + 72
    assert len(rows) == 5 and rows[3][3] == "0" and rows[3][4] == ""
    pngs = sorted((out / "overlays").glob("*.png"))
    assert len(pngs) == 4 and cv2.imread(str(pngs[0])).shape == (424, 512, 3)
    assert (out / "overlay.mp4").exists() or "MP4" in " ".join(summary["notes"])


def test_tracking_mode(setup, tmp_path, capsys):
    _, ts, inp, _ = setup
    out = tmp_path / "track"
    code, stdout, err = run([f"model={ts}", f"input={inp}", f"out={out}", "tracking=true", "overlay=false"], capsys)
    assert code == 0, err
    recs = json.loads((out / "joints.json").read_text())["frames"]
    assert json.loads((out / "joints.json").read_text())["tracking"] is True
    assert all(np.isfinite(np.asarray(r["joints"])).all() for r in recs if r["person"])


def test_init_model_starts_the_track(setup, tmp_path, capsys):
    # a tracking cascade hands the frames without a previous pose to init_model
    model, ts, inp, d = setup
    other = synthetic_model(1, 1, 1, n_trees=2, max_depth=4, n_features=16, n_samples=200, seed=12)
    ck2, ts2 = tmp_path / "start.safetensors", tmp_path / "start.ts"
    other.save(ck2)
    export(ck2, ts2, log=lambda s: None)
    est = Estimator(ts)
    est.set_start(Estimator(ts2))
    x = torch.from_numpy(d[:1])
    q_start, _ = Estimator(ts2)(x)
    assert torch.equal(est(x)[0], q_start)  # no previous pose: the start model's estimate
    assert not torch.equal(est(x, q_start)[0], Estimator(ts2)(x, q_start)[0])  # tracked: this model
    out = tmp_path / "track2"
    code, _, err = run([f"model={ts}", f"init_model={ts2}", f"input={inp}", f"out={out}", "tracking=true",
                        "overlay=false"], capsys)
    assert code == 0, err
    bad = Estimator(ts2)
    bad.camera = dict(bad.camera, width=256)
    with pytest.raises(InferError, match="camera"):
        est.set_start(bad)


def test_truncated_png_is_a_clear_error(setup, tmp_path, capsys):
    _, ts, inp, _ = setup
    bad = tmp_path / "bad"
    bad.mkdir()
    data = (inp / "frame_000.png").read_bytes()
    (bad / "cut.png").write_bytes(data[: len(data) // 3])
    code, _, err = run([f"model={ts}", f"input={bad}", f"out={tmp_path / 'o'}"], capsys)
    assert code == 2 and "cut.png" in err and "truncated" in err
    assert not (tmp_path / "o" / "joints.json").exists()


def test_metres_where_millimetres_expected_and_wrong_size(setup, tmp_path, capsys):
    _, ts, _, d = setup
    bad = tmp_path / "bad"
    bad.mkdir()
    cv2.imwrite(str(bad / "m.png"), np.where(d[0] < 50, np.round(d[0]), 0).astype(np.uint16))  # metres as ints
    code, _, err = run([f"model={ts}", f"input={bad / 'm.png'}", f"out={tmp_path / 'o'}"], capsys)
    assert code == 2 and "looks like metres" in err
    np.save(bad / "mm.npy", np.where(d[0] < 50, d[0] * 1000.0, 0).astype(np.float32))
    np.save(bad / "m.npy", np.where(d[0] < 50, d[0], 0).astype(np.float32))
    code, _, err = run([f"model={ts}", f"input={bad / 'm.npy'}", f"out={tmp_path / 'o'}", "units=mm"], capsys)
    assert code == 2 and "looks like metres" in err
    code, out, err = run([f"model={ts}", f"input={bad / 'mm.npy'}", f"out={tmp_path / 'o2'}"], capsys)
    assert code == 0 and "rescaled" in err
    np.save(bad / "half.npy", np.zeros((212, 256), np.uint16))
    code, _, err = run([f"model={ts}", f"input={bad / 'half.npy'}", f"out={tmp_path / 'o3'}"], capsys)
    assert code == 2 and "256x212" in err and "512x424" in err


def test_tracking_evaluation_runs_one_sequence_per_view(setup, tmp_path, capsys):
    # dataset=PATH: frames in clip order, one track per (clip, view): each view of a clip
    # has its own body and placement
    from hydra import compose, initialize_config_dir

    from cascade_torch.data import build as B
    from cascade_torch.data.dataset import DepthDataset

    _, ts, _, _ = setup
    conf = str(Path(__file__).resolve().parents[2] / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose("build", overrides=["+data=procedural", "data.source.n_clips=2", "data.source.frames_per_clip=30",
                                          "camera=kinect_v2", "data.max_frames=16", "data.batch_size=8",
                                          "data.workers=0", "data.views_per_pose=2", f"data.output={tmp_path / 'ds'}"])
    B.build(cfg)
    ds = DepthDataset(tmp_path / "ds", split="all")
    assert set(ds.views.tolist()) == {0, 1}
    code, stdout, err = run([f"model={ts}", f"dataset={tmp_path / 'ds'}", "split=all", "max_frames=16"], capsys)
    assert code == 0, err
    r = json.loads(stdout.strip().splitlines()[-1])
    n_seq = len({(c, v) for c, v in zip(ds.clips.tolist(), ds.views.tolist())})
    assert r["n_frames"] == 16 and r["n_sequences"] == n_seq
    for mode in ("single_frame", "tracking", "tracking_reinit_10"):
        assert math.isfinite(r[mode]["mean_joint_error_cm"]) and r[mode]["fps"] > 0


# ---------------------------------------------------------------------------- cameras, person
def test_camera_presets_say_their_source():
    from cascade_torch.camera.pinhole import Camera
    from cascade_torch.config import CONF_DIR
    from cascade_torch.runtime.infer import camera_presets, resolve_camera

    names = camera_presets()
    want = {"kinect_v1": (640, 480), "kinect_v2": (512, 424), "azure_nfov": (640, 576), "azure_wfov": (512, 512),
            "realsense_d435": (848, 480), "realsense_d435_720p": (1280, 720), "orbbec": (640, 480)}
    for n, (w, h) in want.items():
        assert n in names
        text = (Path(CONF_DIR) / "camera" / f"{n}.yaml").read_text()
        assert text.startswith("#") and any(w in text for w in ("calibration", "specification", "datasheet")), n
        cam = resolve_camera({}, n)
        assert (cam["width"], cam["height"]) == (w, h)
        Camera.from_dict(cam)
    with pytest.raises(InferError, match="not a preset"):
        resolve_camera({}, "kinect_v9")
    with pytest.raises(InferError, match="fx"):
        resolve_camera({}, "kinect_v1", {"fx": -1.0})


def test_infer_at_another_camera(setup, tmp_path, capsys):
    _, ts, _, _ = setup
    cam = {"width": 640, "height": 480, "fx": 594.21, "fy": 591.04, "cx": 339.31, "cy": 242.74, "near": 0.5,
           "far": 4.5}
    d = sample_frames(cam, 2, seed=5).numpy()
    inp = tmp_path / "v1"
    inp.mkdir()
    np.save(inp / "a.npy", np.where(d[0] < 50, d[0], 0).astype(np.float32))
    # at the model's own camera the frame size is refused
    code, _, err = run([f"model={ts}", f"input={inp}", f"out={tmp_path / 'o0'}"], capsys)
    assert code == 2 and "error:" in err
    outs = []
    for args in (["camera=kinect_v1"], ["camera.width=640", "camera.height=480", "camera.fx=594.21",
                                        "camera.fy=591.04", "camera.cx=339.31", "camera.cy=242.74"]):
        out = tmp_path / f"o{len(outs) + 1}"
        code, _, err = run([f"model={ts}", f"input={inp}", f"out={out}"] + args, capsys)
        assert code == 0, err
        doc = json.loads((out / "joints.json").read_text())
        assert doc["camera"]["width"] == 640 and doc["frames"][0]["person"] is True
        outs.append(np.asarray(doc["frames"][0]["joints"]))
        assert doc["bones"]["source"] == "frames"
    assert np.array_equal(outs[0], outs[1])
    # the eager model at that camera, given the bones infer estimated, gives the same joints
    m = synthetic_model(1, 2, 1, n_trees=3, max_depth=6, n_features=32, n_samples=300, seed=11)
    m.set_camera(cam["fx"], cam["fy"], cam["cx"], cam["cy"], 480, 640)
    with torch.no_grad():
        _, J = m(torch.from_numpy(np.where(d[0] < 50, d[0], 100.0).astype(np.float32)).unsqueeze(0),
                 torch.tensor(doc["bones"]["values"]))
    assert np.abs(outs[0] - J[0].numpy()).max() < 1e-4
    code, _, err = run([f"model={ts}", f"input={inp}", f"out={tmp_path / 'o9'}", "camera=nope"], capsys)
    assert code == 2 and "not a preset" in err


def test_empty_nan_inf_zero_and_centimetre_frames_say_person_false(setup, tmp_path, capsys):
    _, ts, _, d = setup
    inp = tmp_path / "bad"
    inp.mkdir()
    H, W = d[0].shape
    np.save(inp / "a_zero.npy", np.zeros((H, W), np.float32))
    np.save(inp / "b_nan.npy", np.full((H, W), np.nan, np.float32))
    np.save(inp / "c_inf.npy", np.full((H, W), np.inf, np.float32))
    np.save(inp / "d_background.npy", np.full((H, W), 100.0, np.float32))
    out = tmp_path / "out"
    code, _, err = run([f"model={ts}", f"input={inp}", f"out={out}"], capsys)
    assert code == 0, err
    frames = json.loads((out / "joints.json").read_text())["frames"]
    assert len(frames) == 4 and all(f["person"] is False and "joints" not in f for f in frames)
    # centimetres given as metres: refused by the reader, or no person
    np.save(inp / "e_cm.npy", np.where(d[0] < 50, d[0] * 100.0, 0).astype(np.float32))
    code, _, err = run([f"model={ts}", f"input={inp / 'e_cm.npy'}", f"out={tmp_path / 'cm'}", "units=m"], capsys)
    if code == 0:
        assert json.loads((tmp_path / "cm" / "joints.json").read_text())["frames"][0]["person"] is False
    else:
        assert code == 2 and "error:" in err


def test_bones_from_a_t_pose_calibration_or_from_the_frames_never_silently_the_default(setup, tmp_path, capsys):
    from cascade_torch.baselines.calibrate import tpose_frames
    from cascade_torch.camera.pinhole import Camera
    from cascade_torch.skeleton.body import BodySampler

    model, ts, inp, d = setup
    cam = Camera.from_dict(model.camera_dict)
    tall = tpose_frames(1, seed=8, camera=cam, sampler=BodySampler(height=(1.92, 1.92), seed=1))
    tfile = tmp_path / "tpose.npy"
    t0 = tall["depth"][0].numpy()
    np.save(tfile, np.where(t0 < 50, t0, 0).astype(np.float32))
    docs = {}
    for name, extra in (("frames", []), ("calibration", [f"calibrate={tfile}"])):
        out = tmp_path / name
        code, stdout, err = run([f"model={ts}", f"input={inp}", f"out={out}", "overlay=false"] + extra, capsys)
        assert code == 0, err
        docs[name] = json.loads((out / "joints.json").read_text())
        b = docs[name]["bones"]
        assert b["source"] == name and b["method"] == "height_scaled_default_body"
        assert json.loads(stdout.strip().splitlines()[-1])["bones"]["source"] == name
        assert len(b["values"]) == 24 and b["names"][0].endswith("_length")
    cal = docs["calibration"]["bones"]
    assert cal["file"] == str(tfile) and cal["frames"] == 1
    # the calibrated body is the tall one: its height and its bones, not the default adult's
    assert abs(cal["height_m"] - 1.92) < 0.08
    got = torch.tensor(cal["values"])
    err_cal = (got - tall["bones"][0]).abs()[:12].mean()
    err_default = (model.default_bones - tall["bones"][0]).abs()[:12].mean()
    assert err_cal < 0.5 * err_default
    # the bones are used for every frame: the joints follow from them
    rec = docs["calibration"]["frames"][0]
    with torch.no_grad():
        x = torch.from_numpy(np.where(d[0] < 50, d[0], 100.0).astype(np.float32)).unsqueeze(0)
        _, J = Estimator(ts)(x, None, got)
    assert np.abs(np.asarray(rec["joints"]) - J[0].numpy()).max() < 1e-4
    # a calibration file without a person is an error; a recording without one says "default"
    empty = tmp_path / "empty.npy"
    np.save(empty, np.zeros(d[0].shape, np.float32))
    code, _, err = run([f"model={ts}", f"input={inp}", f"out={tmp_path / 'x'}", f"calibrate={empty}"], capsys)
    assert code == 2 and "no person" in err
    nobody = tmp_path / "nobody"
    nobody.mkdir()
    np.save(nobody / "a.npy", np.zeros(d[0].shape, np.float32))
    code, _, err = run([f"model={ts}", f"input={nobody}", f"out={tmp_path / 'y'}", "overlay=false"], capsys)
    assert code == 0, err
    assert json.loads((tmp_path / "y" / "joints.json").read_text())["bones"]["source"] == "default"
    with pytest.raises(InferError, match="positive finite"):
        Estimator(ts).set_bones(torch.zeros(24))


def test_every_kind_of_empty_or_wrong_unit_frame_is_flagged_or_rejected(setup, tmp_path, capsys):
    # issue 19: empty, all-background, NaN, inf, zero and centimetre frames, 100 % flagged
    # (person: false, no joints) or refused with one error line; never a confident default pose
    _, ts, _, d = setup
    H, W = d[0].shape
    body = d[0] < 50
    rng = np.random.default_rng(0)
    few = np.zeros((H, W), np.float32)
    few[rng.integers(0, H, 6), rng.integers(0, W, 6)] = 2.5  # six stray readings
    half = np.full((H, W), np.nan, np.float32)
    half[:, W // 2:] = np.inf
    empty = {
        "zero.npy": np.zeros((H, W), np.float32), "zero.png": np.zeros((H, W), np.uint16),
        "background.npy": np.full((H, W), 100.0, np.float32), "nan.npy": np.full((H, W), np.nan, np.float32),
        "inf.npy": np.full((H, W), np.inf, np.float32), "ninf.npy": np.full((H, W), -np.inf, np.float32),
        "nan_inf.npy": half, "stray.npy": few, "negative.npy": np.full((H, W), -2.5, np.float32),
    }
    wrong_unit = [("cm.png", np.where(body, np.round(d[0] * 100), 0).astype(np.uint16), "auto"),
                  ("cm_int.npy", np.where(body, np.round(d[0] * 100), 0).astype(np.int32), "auto"),
                  ("cm_float.npy", np.where(body, d[0] * 100, 0).astype(np.float32), "auto"),
                  ("cm_float_m.npy", np.where(body, d[0] * 100, 0).astype(np.float32), "m"),
                  ("mm_float_m.npy", np.where(body, d[0] * 1000, 0).astype(np.float32), "m")]

    def save(path, a):
        if path.suffix == ".png":
            cv2.imwrite(str(path), a)
        else:
            np.save(path, a)

    folder = tmp_path / "empty"
    folder.mkdir()
    for name, a in empty.items():
        save(folder / name, a)
    code, _, err = run([f"model={ts}", f"input={folder}", f"out={tmp_path / 'o_empty'}", "overlay=false"], capsys)
    assert code == 0, err
    frames = json.loads((tmp_path / "o_empty" / "joints.json").read_text())["frames"]
    assert len(frames) == len(empty)
    assert all(f["person"] is False and "joints" not in f and "quality" not in f for f in frames), frames
    for name, a, units in wrong_unit:
        save(tmp_path / name, a)
        out = tmp_path / f"o_{name}"
        code, _, err = run([f"model={ts}", f"input={tmp_path / name}", f"out={out}", f"units={units}",
                            "overlay=false"], capsys)
        if code == 0:
            f = json.loads((out / "joints.json").read_text())["frames"][0]
            assert f["person"] is False and "joints" not in f, (name, units)
        else:
            assert code == 2 and err.startswith("error:") and len(err.strip().splitlines()) == 1, (name, err)


def test_frames_with_a_person_say_in_view_and_quality(setup, tmp_path, capsys):
    _, ts, inp, _ = setup
    out = tmp_path / "out"
    code, stdout, err = run([f"model={ts}", f"input={inp}", f"out={out}", "overlay=false"], capsys)
    assert code == 0, err
    frames = json.loads((out / "joints.json").read_text())["frames"]
    for f in frames:
        if f["person"]:
            assert len(f["in_view"]) == 24 and all(isinstance(v, bool) for v in f["in_view"])
            assert 0.0 <= f["quality"] <= 1.0
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["ms_per_quality"] is not None
    code, _, err = run([f"model={ts}", f"input={inp}", f"out={tmp_path / 'nq'}", "overlay=false", "quality=false"],
                       capsys)
    assert code == 0 and all("quality" not in f for f in json.loads((tmp_path / "nq" / "joints.json").read_text())
                             ["frames"])
