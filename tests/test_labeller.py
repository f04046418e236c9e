import numpy as np

from snowlane.agents.classical import Stanley
from snowlane.perception.labeller import ClothoidLabeller
from snowlane.sim.env import LaneKeepingEnv

P = np.polynomial.polynomial


def _frames(snow: str, every: int = 10, steps: int = 300):
    env = LaneKeepingEnv(width=224, height=224, snow=snow, hidden_markers=0, town="maple", low_friction_patches=0)
    obs, _ = env.reset(seed=7)
    ctrl = Stanley()
    for t in range(steps):
        obs, _, term, trunc, _ = env.step(ctrl(obs))
        if term or trunc:
            break
        if t % every == 0:
            st = env.state
            gt = env.route.centerline_coefficients(st.x, st.y, st.yaw, env.proj.index, 1.1)
            yield env, env.camera_image(snowy=True), gt


def test_labels_clear_frames_to_millimetres():
    errors, labelled, total = [], 0, 0
    for env, img, gt in _frames("none"):
        lab = ClothoidLabeller(env.cam).label(img)
        total += 1
        if lab.ok:
            labelled += 1
            xs = np.array([0.5, 1.0])
            errors.append(P.polyval(xs, lab.coefficients) - P.polyval(xs, gt))
        else:
            assert lab.reason and lab.reason != "ok"
    assert labelled >= 0.3 * total
    rmse = np.sqrt(np.mean(np.square(errors), axis=0))
    assert (rmse < 0.01).all(), rmse  # < 1 cm at 0.5 and 1 m ahead (measured ~0.3 cm)


def test_refuses_when_a_marking_is_missing():
    env, img, _ = next(_frames("none"))
    lab = ClothoidLabeller(env.cam)
    assert lab.label(img).ok
    blank = img.copy()
    blank[:, : img.shape[1] // 2] = (86, 86, 90)  # asphalt over the left half: no left marking
    res = lab.label(blank)
    assert not res.ok and res.coefficients is None and "left marking" in res.reason


def test_in_heavy_snow_it_refuses_most_frames_and_what_it_accepts_is_right():
    frames = list(_frames("heavy", every=5))
    results = [(ClothoidLabeller(env.cam).label(img), gt) for env, img, gt in frames]
    ok = [(r, gt) for r, gt in results if r.ok]
    assert len(ok) <= 0.25 * len(results)
    assert all(r.reason for r, _ in results)
    wrong = [abs(P.polyval(0.5, r.coefficients) - P.polyval(0.5, gt)) > 0.05 for r, gt in ok]
    assert sum(wrong) <= max(1, len(ok) // 10)  # a snow streak can pass for a marking, rarely


def test_one_side_labels_from_the_other_marking_and_the_lane_width():
    from snowlane.perception.labeller import LabellerConfig

    env, img, gt = next(_frames("none"))
    blank = img.copy()
    blank[:, : img.shape[1] // 2] = (86, 86, 90)  # no left marking
    res = ClothoidLabeller(env.cam, LabellerConfig(one_side=True)).label(blank)
    assert res.ok and res.reason == "ok (right marking only)"
    xs = np.array([0.5, 1.0])
    assert np.all(np.abs(P.polyval(xs, res.coefficients) - P.polyval(xs, gt)) < 0.02)


def test_a_hypothesis_scores_the_best_cell_within_one_column_of_each_boundary():
    """The score's gather against its definition, cell by cell: per row the best of the columns next to the boundary
    (none counted off the grid), averaged over rows; the weaker side plus a tenth of the stronger; for a grid of
    hypotheses, in meshgrid order."""
    from snowlane.contract.camera import CameraConfig

    lab = ClothoidLabeller(CameraConfig(width=224, height=224))
    rng = np.random.default_rng(0)
    ev = (rng.random((len(lab.xs), len(lab.ys))) * (rng.random((len(lab.xs), len(lab.ys))) > 0.7)).astype(np.float32)
    grid = [rng.uniform(-0.6, 0.6, 7), rng.uniform(-1, 1, 6), rng.uniform(-2, 2, 8)]
    hyps = np.stack(np.meshgrid(*grid, indexing="ij"), axis=-1).reshape(-1, 3)  # the order scores come in
    rows = np.arange(0, len(lab.xs), 2)
    sides = []
    for sign in (1.0, -1.0):
        col = np.rint(lab._boundary_cols(hyps, lab.xs[rows], sign)).astype(int)
        per_row = [[max([ev[r, c] for c in (k - 1, k, k + 1) if 0 <= c < ev.shape[1]], default=0.0)
                    for r, k in zip(rows, cols)] for cols in col]
        sides.append(np.mean(per_row, axis=1))
    want = np.minimum(*sides) + 0.1 * np.maximum(*sides)
    assert np.any(np.abs(col) > ev.shape[1])  # some boundaries run off the grid
    np.testing.assert_allclose(lab._score(ev, grid, rows), want, rtol=1e-12, atol=0)
