"""Self-labelling recorded frames: the classical labeller, labels carried by odometry, the consistency check."""

import json

import numpy as np
import pytest

from snowlane.agents.classical import Stanley
from snowlane.eval.rollout import run_episode
from snowlane.logs.reader import read_truth
from snowlane.logs.recording import RolloutRecorder, session_metadata
from snowlane.sim.env import LaneKeepingEnv
from snowlane.transfer.dataset import load
from snowlane.transfer.selflabel import HindsightConfig, SelfLabelConfig, hindsight_labels, self_label

P = np.polynomial.polynomial


@pytest.fixture(scope="module")
def clear_drive(tmp_path_factory):
    """A drive on clear markings (the labeller accepts about half the frames), recorded as a car would."""
    folder = tmp_path_factory.mktemp("clear")
    env = LaneKeepingEnv(width=224, height=224, snow="none", hidden_markers=0, town="maple", low_friction_patches=0)
    rec = RolloutRecorder(folder, "session", session_metadata({"town": "maple"}, "stanley", 7), rrd=False)
    run_episode(env, Stanley(), seed=7, max_steps=240, recorder=rec)
    rec.close()
    env.close()
    return folder


def _errors(ds, labels, truth):
    out = []
    for n, i, c in zip(labels.drive, labels.index, labels.coefficients):
        lane = truth[int(ds.drives[n].step[i])]["lane"]
        out.append(P.polyval(0.5, c) - P.polyval(0.5, [lane[f"c{k}"] for k in range(4)]))
    return np.abs(np.array(out))


def test_labels_come_from_the_labeller_and_are_carried_where_it_refuses(clear_drive):
    ds = load(clear_drive)
    labels = self_label(ds, SelfLabelConfig())
    c = labels.counts
    assert c["frames"] == 240 and c["labelled"] >= 60 and c["carried"] >= 10
    assert c["labelled"] + c["carried"] + sum(c["rejected"].values()) == c["frames"]
    err = _errors(ds, labels, read_truth(clear_drive / "session.mcap"))
    assert np.median(err[~labels.carried]) < 0.01 and np.median(err[labels.carried]) < 0.02  # against the truth


def _truth_per_frame(folder, d):
    truth = read_truth(folder / "session.mcap")
    return np.array([[truth[int(d.step[i])]["lane"][f"c{k}"] for k in range(4)] for i in np.flatnonzero(d.has_frame)])


def test_hindsight_labels_see_the_far_field_from_later_frames(clear_drive):
    """Near-to-far labels: each frame's centreline up to 1 m ahead, from only the near 0.2 m of what the car
    perceived at later frames (carried back by the T265). A perception that reports no curvature at all has its
    far-field error measured by them as the truth measures it, where the labeller's own labels see none of it."""
    ds = load(clear_drive)
    d = ds.drives[0]
    true = _truth_per_frame(clear_drive, d)
    assert np.percentile(np.abs(true[:, 2]), 90) > 1.0  # the drive has sharp curves
    row = {int(i): k for k, i in enumerate(np.flatnonzero(d.has_frame))}
    at = np.array([0.0, 1 / 3, 2 / 3, 1.0])[None, :] ** np.arange(4)[:, None]
    for near in (true, true * [1, 1, 0, 0]):
        labels = hindsight_labels(ds, [near])
        c = labels.counts
        assert len(labels) >= 0.5 * c["frames"] and c["labelled"] + c["carried"] + sum(c["rejected"].values()) == c["frames"]
        t = true[[row[int(i)] for i in labels.index]]
        label_rms = np.sqrt((((labels.coefficients - t) @ at) ** 2).mean(0))
        assert np.all(label_rms[1:] < 0.015), label_rms  # measured 0.3 / 0.7 / 0.8 cm with the true near field
        perceived = near[[row[int(i)] for i in labels.index]]
        true_err = np.sqrt((((perceived - t) @ at) ** 2).mean(0))[-1]
        measured = np.sqrt((((perceived - labels.coefficients) @ at) ** 2).mean(0))[-1]
        assert abs(measured - true_err) < 0.2 * true_err + 0.01, (measured, true_err)
    assert true_err > 0.04  # no curvature reported: 5.9 cm off at 1 m on the frames labelled, and the labels say so
    with pytest.raises(ValueError, match="drive 0"):
        hindsight_labels(ds, [true[:-1]])
    with pytest.raises(ValueError, match="for 2 drives"):
        hindsight_labels(ds, [true, true])
    assert len(hindsight_labels(ds, [true], HindsightConfig(reach_m=50.0))) == 0  # no drive this long


def test_labels_the_odometry_contradicts_are_rejected(clear_drive):
    ds = load(clear_drive)
    d = ds.drives[0]
    d.t265[:, 3] += np.where(np.arange(len(d.t265)) % 2 == 0, 0.1, -0.1)  # odometry jumping 20 cm sideways
    labels = self_label(ds, SelfLabelConfig())
    assert labels.counts["rejected"].get("the odometry contradicts the labeller", 0) >= 30



def test_only_labels_the_odometry_confirms_are_carried(clear_drive, monkeypatch):
    """Two consecutive frames that see the same wrong lane agree with each other; carried into a stretch the
    labeller refuses, they would label it wrongly. A label is carried only when other labelled frames confirm it."""
    import snowlane.transfer.selflabel as sl
    from snowlane.perception.labeller import Label

    ds = load(clear_drive)
    d = ds.drives[0]
    true = _truth_per_frame(clear_drive, d)
    wrong = np.array([0.12, -0.4, 0.0, 0.0])  # a lane 10 cm to the left, crossing the view

    class Scripted:  # frames in order: refused up to 40 but for 20 and 21 (the wrong lane); then the truth, every
        # third frame refused
        def __init__(self, *a, **k):
            self.n = -1

        def label(self, image):
            self.n += 1
            if self.n in (20, 21):
                return Label(wrong, "ok")
            return Label(true[self.n], "ok") if self.n > 40 and self.n % 3 else Label(None, "left marking not visible")

    monkeypatch.setattr(sl, "ClothoidLabeller", Scripted)
    for keep in (True, False):
        labels = self_label(ds, SelfLabelConfig(keep_unconfirmed=keep))
        row = {int(i): k for k, i in enumerate(np.flatnonzero(d.has_frame))}
        err = np.abs(labels.coefficients[:, 0] - true[[row[int(i)] for i in labels.index], 0])
        carried = labels.index[labels.carried]
        assert len(carried) >= 30 and carried.min() > 40  # only the confirmed labels are carried
        e = err[labels.carried]  # the wrong lane is 10 cm off
        assert np.median(e) < 0.01 and np.percentile(e, 90) < 0.05, e
        own_wrong = {20, 21} & set(labels.index[~labels.carried].tolist())
        assert own_wrong == ({20, 21} if keep else set())  # unconfirmed: kept as its own label, or refused
        assert labels.counts["labelled"] + labels.counts["carried"] + sum(labels.counts["rejected"].values()) == 240

def test_fine_tune_perception_writes_weights_the_pipeline_loads(clear_drive, tmp_path, capsys):
    from snowlane.cli import main
    from snowlane.perception.pipeline import PerceptionPipeline

    out = tmp_path / "centerline.pt"
    assert main(["fine-tune", "perception", str(clear_drive), "--out", str(out), "--steps", "20", "--every", "1",
                 "--rehearsal", "12", "--twin-check", "24", "--twin-tolerance", "0", "--shift-m", "0.08",
                 "--bend", "0.4"]) == 0
    text = capsys.readouterr().out
    assert "labelled" in text and "carried" in text and "twin check frames" in text
    report = json.loads((tmp_path / "centerline.report.json").read_text())
    assert report["frames_labelled"] > 0
    assert report["held_out_moved_frames"] == report["held_out_frames"] > 0  # scored as recorded and moved
    # what is kept is the best on the held-out recorded frames among those no worse on the twin check frames,
    # over all of them and in each band of road curvature
    twin, bands = report["twin_check_error_m"], report["twin_check_bands_m"]
    assert twin["after"] <= twin["before"] + 1e-9
    assert len(bands["before"]) == 3 and all(a <= b + 1e-12 for a, b in zip(bands["after"], bands["before"]))
    ok = [h for h in report["history"]
          if h[3] <= twin["before"] and all(a <= b for a, b in zip(h[4], bands["before"]))]
    assert report["held_out_label_error_m"]["after"] == min(h[2] for h in ok)
    assert "by road curvature" in text
    pipe = PerceptionPipeline(centerline_weights=out, desnow=False)
    frame = load(clear_drive).drives[0].frame(0)
    assert np.isfinite(pipe(frame).coefficients).all()


def test_the_forgetting_check_holds_in_every_curvature_band():
    from snowlane.transfer.perception import Candidate, curvature_bands

    coef = np.zeros((9, 4))
    coef[:, 2] = [0.0, -0.01, 0.02, 0.2, -0.25, 0.3, 0.8, -0.9, 1.0]
    bands = curvature_bands(coef)
    assert [list(np.flatnonzero(b)) for b in bands] == [[0, 1, 2], [3, 4, 5], [6, 7, 8]]
    start = Candidate(0, 1.0, 0.10, 0.050, {}, (0.02, 0.04, 0.08))
    # better on average, but 20 % worse on the sharpest curves: refused at a 10 % tolerance
    assert not Candidate(100, 1.0, 0.05, 0.045, {}, (0.01, 0.02, 0.096)).within(start, 0.10)
    assert Candidate(100, 1.0, 0.05, 0.045, {}, (0.01, 0.02, 0.086)).within(start, 0.10)
    assert not Candidate(100, 1.0, 0.05, 0.056, {}, (0.02, 0.04, 0.08)).within(start, 0.10)
    nan = float("nan")
    assert Candidate(100, 1.0, 0.05, nan, {}).within(Candidate(0, 1.0, 0.1, nan, {}), 0.0)  # twin not measured


def test_weights_are_interpolated_toward_the_start_and_counters_kept():
    import torch

    from snowlane.transfer.perception import interpolate

    start = {"w": torch.zeros(3), "n": torch.tensor(0)}
    end = {"w": torch.tensor([2.0, 4.0, -2.0]), "n": torch.tensor(7)}
    mid = interpolate(start, end, 0.25)
    assert torch.allclose(mid["w"], torch.tensor([0.5, 1.0, -0.5])) and int(mid["n"]) == 7
    assert torch.equal(interpolate(start, end, 1.0)["w"], end["w"])


@pytest.mark.parametrize("layers", ["encoder", "early"])
def test_frozen_layers_keep_their_weights_and_statistics(layers):
    import torch

    from snowlane.perception.centerline import SHIPPED_WEIGHTS, load_centerline, loss_fn
    from snowlane.transfer.perception import trainable

    model = load_centerline(SHIPPED_WEIGHTS)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    model.train()
    opt = torch.optim.AdamW(trainable(model, layers), lr=1e-2)
    x, y = torch.rand(4, 3, 128, 128), torch.randn(4, 4) * 0.1
    loss_fn(model, x, y).backward()
    opt.step()
    after = model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k]) and before[k].is_floating_point()}
    assert any(k.startswith("stages.0.") for k in changed)  # what learns, learnt
    assert not any(k.startswith("head.") for k in changed)  # the geometry head is frozen in both
    frozen = ("fuse.", "stages.2.", "stages.3.") if layers == "early" else ()
    assert not any(k.startswith(frozen) for k in changed) if frozen else any(k.startswith("fuse.") for k in changed)


def test_fine_tune_perception_says_when_too_few_frames_can_be_labelled(tmp_path):
    from conftest import synthetic_recording

    from snowlane.transfer.perception import PerceptionTuneConfig, fine_tune_perception

    synthetic_recording(tmp_path / "s" / "session.mcap", steps=90)  # black frames: nothing to label
    with pytest.raises(ValueError, match="could be labelled"):
        fine_tune_perception(tmp_path, PerceptionTuneConfig(out=str(tmp_path / "w.pt")))


def test_rehearsal_frames_are_labelled_twin_frames_drawn_by_seed():
    from snowlane.perception.centerline import SHIPPED_WEIGHTS, lateral_offsets, load_centerline, predict
    from snowlane.sim.dataset import rehearsal_frames

    frames, coef = rehearsal_frames(12, 128, seed=3)
    assert frames.shape == (12, 128, 128, 3) and frames.dtype == np.uint8 and coef.shape == (12, 4)
    again, coef2 = rehearsal_frames(12, 128, seed=3)
    assert np.array_equal(frames, again) and np.array_equal(coef, coef2)
    # the sim-trained DCNN reads them as it reads its training frames: near the labels 0.5 m ahead
    err = np.abs(lateral_offsets(predict(load_centerline(SHIPPED_WEIGHTS), frames)) - lateral_offsets(coef))[:, 1]
    assert np.median(err) < 0.05



def test_l2sp_keeps_the_learning_layers_near_the_sim_trained_weights(clear_drive, tmp_path):
    from snowlane.perception.centerline import SHIPPED_WEIGHTS, load_centerline
    from snowlane.transfer.perception import PerceptionTuneConfig, fine_tune_perception, trainable

    start = [p.detach().clone() for p in trainable(load_centerline(SHIPPED_WEIGHTS), "early")]
    moved = {}
    for l2sp in (0.0, 100.0):
        out = tmp_path / f"l2sp-{l2sp}.pt"
        fine_tune_perception(clear_drive, PerceptionTuneConfig(out=str(out), steps=20, batch=16, every=1, rehearsal=0,
                                                               twin_check=0, l2sp=l2sp, lr=1e-3,
                                                               layers="early"))
        now = trainable(load_centerline(out), "early")
        moved[l2sp] = sum(float(((p.detach() - q) ** 2).sum()) for p, q in zip(now, start))
    assert 0 < moved[100.0] < 0.5 * moved[0.0], moved


def test_hindsight_labels_fill_the_frames_the_labeller_leaves_out(clear_drive, tmp_path):
    """`fine-tune perception --hindsight`: the frames neither labelled nor carried get hindsight labels, and no
    frame gets two."""
    from snowlane.transfer.perception import PerceptionTuneConfig, fine_tune_perception
    from snowlane.transfer.selflabel import add_labels

    counts = {}
    for hindsight in (False, True):
        r = fine_tune_perception(clear_drive, PerceptionTuneConfig(out=str(tmp_path / f"h{hindsight}.pt"), steps=2,
                                                                   batch=8, every=1, rehearsal=0, twin_check=0,
                                                                   hindsight=hindsight))
        counts[hindsight] = r["frames_labelled"]
        labels = r["labels"]
    assert labels["hindsight"] >= 4 and counts[True] == counts[False] + labels["hindsight"]  # measured: 8 more
    ds = load(clear_drive)
    own = self_label(ds, SelfLabelConfig())
    merged = add_labels(own, own, "again")
    assert merged.counts["again"] == 0 and len(merged) == len(own)


def test_snowed_views_are_learnt_and_scored_beside_the_recorded_ones(clear_drive, tmp_path):
    """`fine-tune perception --snow heavy`: the held-out frames are scored as recorded and snowed (a copy of each),
    the snowed copy reads differently (the snow is there), and an unknown level is refused by name."""
    from snowlane.transfer.perception import PerceptionTuneConfig, fine_tune_perception

    base = dict(steps=2, batch=8, every=1, rehearsal=0, twin_check=0, shift_m=0.0)
    plain = fine_tune_perception(clear_drive, PerceptionTuneConfig(out=str(tmp_path / "p.pt"), **base))
    snowy = fine_tune_perception(clear_drive, PerceptionTuneConfig(out=str(tmp_path / "s.pt"), snow="heavy", **base))
    assert plain["held_out_moved_frames"] == 0 and snowy["held_out_moved_frames"] == snowy["held_out_frames"] > 0
    before = (plain["held_out_label_error_m"]["before"], snowy["held_out_label_error_m"]["before"])
    assert before[1] != pytest.approx(before[0], rel=1e-3)  # the same start weights on more (snowed) frames
    with pytest.raises(ValueError, match="snow must be one of light, heavy"):
        PerceptionTuneConfig(snow="blizzard").validate()


def test_a_view_moved_sideways_and_turned_matches_the_twin_rendered_there():
    """The viewpoint augmentation: a frame re-seen from 6 cm to the left and 0.07 rad turned is the frame the twin
    renders from there (on the ground, where the old view saw it), and its label is the truth there."""
    import math

    from snowlane.perception.views import shifted_views

    env = LaneKeepingEnv(width=224, height=224, snow="none", hidden_markers=0, town="maple", low_friction_patches=0)
    env.reset(seed=3)
    for _ in range(60):
        env.step(np.array([0.0, 0.3]))
    x, y, yaw = env.state.x, env.state.y, env.state.yaw
    before, coef = env.camera_image(snowy=False).copy(), env.coefficients().copy()
    dy, dyaw = 0.06, 0.07
    env.place(x - math.sin(yaw) * dy, y + math.cos(yaw) * dy, yaw + dyaw)
    there, truth = env.camera_image(snowy=False).copy(), env.coefficients().copy()
    env.close()
    moved, label = shifted_views(before[None], coef[None], np.array([dy]), np.array([dyaw]))
    assert np.max(np.abs(P.polyval([0.0, 0.5, 1.0], label[0]) - P.polyval([0.0, 0.5, 1.0], truth))) < 0.002
    ground = slice(120, 224)  # below the horizon, where the markings are
    err = np.abs(moved[0][ground].astype(int) - there[ground].astype(int)).mean()
    assert err < 0.35 * np.abs(before[ground].astype(int) - there[ground].astype(int)).mean()  # measured 6.3 vs 23.6
    assert np.array_equal(moved[0][:60], before[:60])  # the sky is kept


def test_a_view_bent_into_a_curve_moves_each_ground_row_by_the_bend_and_its_label_with_it():
    """The curvature augmentation: the frame of a straight road, bent by curvature k, is the same ground with every
    point X ahead moved k/2 X^2 sideways. Checked in an independent bird's-eye warp (the labeller's grid): each row's
    best lateral match against the unbent row is that shift; the label's c2 moves by k/2 and nothing else does."""
    from snowlane.contract.camera import CameraConfig, project_ground
    from snowlane.perception.labeller import ClothoidLabeller
    from snowlane.perception.views import bend_source, bent_views

    cam = CameraConfig(width=224, height=224)
    ground = np.array([[x, y] for x in (0.4, 0.8, 1.3) for y in (-0.1, 0.0, 0.12)])
    for bend in (0.2, -0.3):  # bend_source undoes the bend: (X, Y + b X^2) comes from (X, Y)
        moved = project_ground(cam, (0.0, 0.0, 0.0), ground + np.c_[np.zeros(len(ground)), bend * ground[:, 0] ** 2])
        src = np.stack(bend_source(cam, bend, moved[:, 0], moved[:, 1]), axis=1)
        assert np.allclose(src, project_ground(cam, (0.0, 0.0, 0.0), ground), atol=1e-6)
    env = LaneKeepingEnv(width=224, height=224, snow="none", hidden_markers=0, town="maple", low_friction_patches=0)
    env.reset(seed=3)
    for _ in range(60):
        env.step(np.array([0.0, 0.3]))
    before, coef = env.camera_image(snowy=False).copy(), env.coefficients().copy()
    env.close()
    k = 0.6
    bent, label = bent_views(before[None], coef[None], np.array([k]), cam)
    assert np.allclose(label[0], coef + [0.0, 0.0, k / 2, 0.0], atol=1e-6)
    assert np.array_equal(bent[0][:60], before[:60])  # the sky is kept
    lab = ClothoidLabeller(cam)
    a, b = lab.birdseye(before).mean(axis=2), lab.birdseye(bent[0]).mean(axis=2)
    cell = lab.cfg.cell_m
    checked = 0
    for r, x in enumerate(lab.xs):
        row_a, row_b = a[r] - a[r].mean(), b[r] - b[r].mean()
        if x < 0.4 or x > 1.0 or row_a.std() < 5:  # rows with markings in view
            continue
        # the grid's column 0 is the leftmost: a point moved left by k/2 x^2 is that many cells to the left
        expected = -(k / 2) * x ** 2 / cell
        shifts = np.arange(int(expected) - 15, int(expected) + 16)  # within half a lane: the lines repeat beyond
        score = [np.dot(row_a[max(0, -s):len(row_a) - max(0, s)], row_b[max(0, s):len(row_b) - max(0, -s)])
                 / (len(row_a) - abs(s)) for s in shifts]
        assert abs(shifts[int(np.argmax(score))] - expected) <= 1.0, (x, expected)  # within a cell (1 cm)
        if abs(expected) >= 8:  # and the rows did move: unshifted they disagree
            assert max(score) > 2 * np.dot(row_a, row_b) / len(row_a), x
        checked += 1
    assert checked >= 5
