"""Selection that estimates the error between grid points: grouped folds, the regression
baselines as FIS files, the LM optimiser (batched folds, variable projection), and what
the trainer writes into each file (validation, training domain)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from guidelube.fis import Evaluator

pytest.importorskip("skfuzzy")

from guidelube_tools.anfis import lm  # noqa: E402
from guidelube_tools.anfis.baselines import fit_linear, fit_quadratic, quadratic_value  # noqa: E402
from guidelube_tools.anfis.data import read_dataset  # noqa: E402
from guidelube_tools.anfis.export import to_fis_model  # noqa: E402
from guidelube_tools.anfis.folds import grouped_folds  # noqa: E402
from guidelube_tools.anfis.hybrid import train as hybrid_train  # noqa: E402
from guidelube_tools.anfis.init import genfis_grid  # noqa: E402
from guidelube_tools.anfis.select import GATE_FACTOR, Candidate, Estimate, consequent_count  # noqa: E402
from guidelube_tools.anfis.trainer import (  # noqa: E402
    TrainOptions,
    cv_of,
    level_counts,
    run_training,
    training_domain,
)

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tools" / "guidelube_tools" / "sim" / "data"
INPUTS = ["speed_rpm", "doc_mm", "feed_mm_rev"]


def friction_data():  # type: ignore[no-untyped-def]
    return read_dataset(DATA / "table_4_6_friction.csv", INPUTS, "FKZ_N")


def friction() -> tuple[np.ndarray, np.ndarray]:
    ds = friction_data()
    return ds.x, ds.y


def as_file(model, names=INPUTS):  # type: ignore[no-untyped-def]
    return to_fis_model(model, name="m", role="friction", input_names=list(names),
                        output_name="kinetic_friction_z_n", output_range=None,
                        description="", provenance={"trainer": "test"})


def test_grouped_folds_hold_out_whole_interior_levels_and_their_combinations() -> None:
    x, _ = friction()
    folds = grouped_folds(x, INPUTS)
    # interior levels: speed 500, 750; doc 1.0; feed 0.25, 0.4 -> 5 single, 8 pairs, 4 triples
    assert [sum(f.depth == d for f in folds) for d in (1, 2, 3)] == [5, 8, 4]
    for f in folds:
        assert not np.any(f.train & f.test)
        for i in range(3):
            levels = np.unique(x[f.test, i])
            lo, hi = x[:, i].min(), x[:, i].max()
            # an input the fold holds out: one interior level, absent from training
            if len(levels) == 1 and not np.any(x[f.train, i] == levels[0]):
                assert lo < levels[0] < hi
    single = next(f for f in folds if f.label == "speed_rpm=500")
    assert single.test.sum() == 12 and np.all(x[single.train, 0] != 500)
    triple = next(f for f in folds if f.depth == 3)
    # every input between training levels at once: one row, trained on 3 x 2 x 3 = 18
    assert triple.test.sum() == 1 and triple.train.sum() == 18


def test_continuous_inputs_are_grouped_into_interior_bins() -> None:
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, size=(400, 2))
    folds = grouped_folds(x, ["a", "b"])
    assert [f.label for f in folds if f.depth == 1][0].startswith("a=")
    assert sum(f.depth == 1 for f in folds) == 4  # 4 bins each, 2 interior
    for f in folds:
        assert f.test.any() and f.train.sum() >= 4


def test_linear_baseline_is_a_one_rule_first_order_file_equal_to_least_squares() -> None:
    x, y = friction()
    model = fit_linear(x, y)
    fis = as_file(model)
    assert fis.n_rules == 1 and fis.order == 1
    design = np.column_stack([x, np.ones(len(y))])
    coef = np.linalg.lstsq(design, y, rcond=None)[0]
    pred, _ = Evaluator(fis).evaluate_batch(x)
    assert np.allclose(pred, design @ coef, atol=1e-6)


def test_quadratic_baseline_file_evaluates_as_the_polynomial_inside_the_ranges() -> None:
    x, y = friction()
    fis = as_file(fit_quadratic(x, y))
    assert fis.n_rules == 8 and {mf.type for i in fis.inputs for mf in i.mfs} == {"trimf"}
    rng = np.random.default_rng(0)
    pts = x.min(axis=0) + rng.random((300, 3)) * (x.max(axis=0) - x.min(axis=0))
    pred, _ = Evaluator(fis).evaluate_batch(pts)
    assert np.allclose(pred, quadratic_value(x, y, pts), atol=1e-8)
    # and it is a real quadratic: a curvature a linear fit cannot follow
    assert np.sqrt(np.mean((Evaluator(fis).evaluate_batch(x)[0] - y) ** 2)) < 3.6


def test_lm_gradient_is_the_derivative_of_the_projected_error() -> None:
    x, y = friction()
    model = genfis_grid(x, [2, 2, 2], "gbellmf", 1)
    z = model.normalise(x)
    st = lm._Structure(mf_type="gbellmf", rules=model.rules, order=1, is_grid=True,
                       counts=[2, 2, 2], p=3, onehot=[model.rule_onehot(i) for i in range(3)])
    prob = lm._Problem(st, z, (y - y.mean())[None, :], np.ones((1, len(y))), 1e-4, lambda: False)
    theta = [p[None].copy() for p in model.premise]
    ev = prob.evaluate(theta)
    assert ev is not None
    hg = prob.jacobian(ev)
    assert hg is not None
    g = hg[1][0]  # J^T r: minus half the gradient of the error in theta
    eps = 1e-6
    k = 0
    for i, t in enumerate(theta):
        for j in range(t.shape[1]):
            for p in range(t.shape[2]):
                up = [u.copy() for u in theta]
                dn = [u.copy() for u in theta]
                up[i][0, j, p] += eps
                dn[i][0, j, p] -= eps
                e_up, e_dn = prob.evaluate(up), prob.evaluate(dn)
                assert e_up is not None and e_dn is not None
                numeric = (e_up.sse[0] + prob.lam[0] * (e_up.c[0] @ e_up.c[0])
                           - e_dn.sse[0] - prob.lam[0] * (e_dn.c[0] @ e_dn.c[0])) / (2 * eps)
                assert -2 * g[k] == pytest.approx(numeric, rel=1e-4, abs=1e-4)
                k += 1


def test_lm_in_10_iterations_trains_lower_than_matlab_step_rule_in_50() -> None:
    x, y = friction()
    for shape, mf in (((2, 2, 2), "gbellmf"), ((3, 3, 3), "gaussmf")):
        init = genfis_grid(x, list(shape), mf, 1)
        matlab = hybrid_train(init.copy(), x, y, 50, ridge=1e-4)
        res = lm.train_batch([init.copy()], x, y, None, 10, ridge=1e-4)
        assert res is not None
        assert res[0].train_rmse[-1] < min(matlab.train_rmse), shape
        # monotone: a step is only kept when it lowers the error
        assert all(b <= a for a, b in zip(res[0].train_rmse, res[0].train_rmse[1:], strict=False))


def test_batched_folds_train_as_each_fold_would_alone() -> None:
    x, y = friction()
    init = genfis_grid(x, [2, 2, 2], "gaussmf", 1)
    masks = np.stack([x[:, 0] != 500, x[:, 1] != 1.0, np.ones(len(y), dtype=bool)])
    batch = lm.train_batch([init.copy() for _ in masks], x, y, masks.astype(float), 6,
                           ridge=np.array([1e-4, 1e-4, 1e-1]))
    assert batch is not None
    for k, ridge in enumerate([1e-4, 1e-4, 1e-1]):
        alone = lm.train_batch([init.copy()], x, y, masks[k:k + 1].astype(float), 6, ridge=ridge)
        assert alone is not None
        assert np.allclose(batch[k].model.predict(x), alone[0].model.predict(x), rtol=1e-7)


@pytest.mark.parametrize("keep_firing", [True, False])
def test_data_in_many_chunks_train_as_in_one(monkeypatch, keep_firing) -> None:  # type: ignore[no-untyped-def]
    # chunking (large data) gives the one-chunk result, trace and all: a plain fit keeping
    # its firing between passes, and (not kept) folds that move at different iterations
    # (the in-place merge and the partial Jacobians)
    rng = np.random.default_rng(3)
    x = rng.uniform(0, 1, (3000, 3))
    y = 10 * np.sin(3 * x[:, 0]) + 5 * x[:, 1] ** 2 + 3 * x[:, 2] + rng.normal(0, 0.3, 3000)
    init = genfis_grid(x, [3, 2, 2], "gbellmf", 1)
    masks = np.stack([x[:, 0] < 0.6, x[:, 1] > 0.3, np.ones(3000, dtype=bool)]).astype(float)
    if keep_firing:
        masks = masks[2:]  # the firing is kept for a plain fit only

    def run():  # type: ignore[no-untyped-def]
        trace: dict[int, np.ndarray] = {}
        res = lm.train_batch([init.copy() for _ in masks], x, y, masks, 6,
                             ridge=np.array([1e-6, 1e-4, 1e-2])[-len(masks):], trace=trace)
        assert res is not None
        return res, trace

    monkeypatch.setattr(lm, "CHUNK_BYTES", 2**30)  # one chunk
    one, one_trace = run()
    monkeypatch.setattr(lm, "CHUNK_BYTES", 3 * 48 * 8 * 3 * 200)  # 200 rows a chunk
    monkeypatch.setattr(lm, "FIRING_CACHE_BYTES", 2**40 if keep_firing else 0)
    many, many_trace = run()
    for a, b in zip(one, many, strict=True):
        assert a.train_rmse == pytest.approx(b.train_rmse, rel=1e-6)  # sums in another order
        assert np.allclose(a.model.predict(x), b.model.predict(x), rtol=1e-6, atol=1e-6)
    assert sorted(one_trace) == sorted(many_trace) == [1, 2, 3, 4, 5, 6]
    assert all(np.allclose(one_trace[k], many_trace[k], rtol=1e-6, atol=1e-6) for k in one_trace)


def test_a_search_split_into_small_batches_scores_as_one_batch(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # the folds x ridges batch is split under a memory bound; each fold trains alone, so the
    # scores are those of one batch (parts that stop early are padded with their last)
    from guidelube_tools.anfis import select as sel

    x, y = friction()
    group = [Candidate(init="grid", mf_type="gaussmf", order=1, ridge=r, mf_counts=(2, 2, 2))
             for r in (1e-9, 1e-4, 1e-1)]
    random, grouped = sel.make_folds(x, INPUTS, 8, 0)
    one = sel.cross_validate(group, x, y, random, grouped, 10, 0)
    monkeypatch.setattr(sel, "BATCH_BYTES", 1)  # one model a batch
    parts = sel.cross_validate(group, x, y, random, grouped, 10, 0)
    assert one is not None and parts is not None and len(one) == len(parts) == 15
    for a, b in zip(one, parts, strict=True):
        assert a.candidate == b.candidate
        assert np.allclose(a.grouped.predicted, b.grouped.predicted, rtol=1e-9)
        assert np.allclose(a.random.predicted, b.random.predicted, rtol=1e-9)


def test_large_data_are_cross_validated_on_a_seeded_sample_and_trained_on_all(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import guidelube_tools.anfis.trainer as tr

    monkeypatch.setattr(tr, "CV_MAX_ROWS", 40)
    out = run_training(TrainOptions(data=str(DATA / "table_4_6_friction.csv"), inputs=INPUTS,
                                    target="FKZ_N", folds=4, cv_epochs=2, epochs=2))
    assert any("seeded sample of 40 of the 48 rows" in n for n in out.notes)
    assert out.metrics["train_rows"] == 48 and len(out.fis.training_domain.points) == 48
    assert out.cv is not None and out.cv.random is not None and out.cv.random.actual.size == 40
    x, y = friction()
    xs, ys = tr.cv_sample(x, y, 0)
    assert xs.shape == (40, 3) and np.array_equal(tr.cv_sample(x, y, 0)[1], ys)
    assert all(any(np.array_equal(row, r) for r in x) for row in xs)


def test_level_counts_say_right_too_low_and_too_high() -> None:
    est = Estimate("grouped-cv", 2, np.arange(4), np.array([1, 1, 3, 3]),
                   actual=np.array([510.0, 540.0, 550.0, 565.0]),
                   predicted=np.array([514.0, 529.0, 561.0, 566.0]))
    counts = level_counts(est)
    assert counts["levels_n"] == [515.0, 530.0, 545.0, 560.0]
    assert counts["all"] == {"rows": 4, "right": 2, "too_low": 1, "too_high": 1}
    assert counts["all_inputs_between"] == {"rows": 2, "right": 1, "too_low": 0, "too_high": 1}


def test_training_domain_lists_distinct_conditions_and_stays_bounded() -> None:
    x, _ = friction()
    dom = training_domain(np.vstack([x, x]), INPUTS)
    assert len(dom["points"]) == 48 and dom["inputs"] == INPUTS
    big = np.random.default_rng(0).uniform(0, 1, size=(20_000, 3))
    assert len(training_domain(big, ["a", "b", "c"])["points"]) <= 4096


def test_default_training_never_ships_worse_than_the_best_baseline_and_fills_the_file() -> None:
    out = run_training(TrainOptions(data=str(DATA / "table_4_6_friction.csv"), inputs=INPUTS,
                                    target="FKZ_N"))
    baselines = [s for s in out.scores if s.candidate.is_baseline]
    assert {s.candidate.init for s in baselines} == {"linear", "quadratic", "power", "power_pairs"}
    assert out.cv is not None and out.cv.grouped is not None and out.cv.extrapolation is not None
    assert out.cv.rmse <= min(s.rmse for s in baselines)
    assert out.cv.extrapolation.rmse <= min(s.extrapolation.rmse for s in baselines)
    assert [s.rmse for s in out.scores] == sorted(s.rmse for s in out.scores)
    # no set-up with more consequents than rows is searched (the source's [4 3 4] first
    # order has 192 for 48): asked for, it loses between the grid points on the same folds
    assert all(s.candidate.is_baseline or consequent_count(
        math.prod(s.candidate.mf_counts) or s.candidate.clusters, 3, s.candidate.order) <= 48
        for s in out.scores)
    source = cv_of(Candidate(init="grid", mf_type="gbellmf", order=1, ridge=1e-9,
                             mf_counts=(4, 3, 4)), friction_data(), 8, 10, 0)
    assert source and all(out.cv.rmse < s.rmse for s in source)
    m = out.metrics
    assert m["selected_by"] == "grouped-cv + extrapolation-cv" and m["grouped_cv_folds"] == 17
    assert m["extrapolation_cv_folds"] == 18 and m["extrapolation_cv_rows"] == 124
    v = out.fis.validation
    assert v is not None and v.method == "grouped-cv" and v.folds == 17 and v.rows == 96
    assert v.rmse == pytest.approx(m["grouped_cv_rmse"])
    assert v.residual_quantiles.max == pytest.approx(np.abs(out.cv.grouped.residual).max())
    dom = out.fis.training_domain
    assert dom is not None and len(dom.points) == 48 and dom.inputs == INPUTS
    levels = m["grouped_cv_levels"]["all"]
    assert levels["rows"] == 96 and levels["right"] + levels["too_low"] + levels["too_high"] == 96


def test_a_fuzzy_model_is_chosen_where_the_data_are_not_polynomial(tmp_path: Path) -> None:
    # a bump in feed: no quadratic follows it, a grid of Gaussians does
    grid = np.array(np.meshgrid([250, 1000], [0.5, 1.5], np.linspace(0.1, 0.5, 9),
                                indexing="ij")).reshape(3, -1).T
    y = 500 + 50 * np.exp(-(((grid[:, 2] - 0.3) / 0.08) ** 2)) + 0.01 * grid[:, 0]
    path = tmp_path / "bump.csv"
    path.write_text("speed_rpm,doc_mm,feed_mm_rev,FKZ_N\n"
                    + "".join(f"{a},{b},{c},{t}\n" for (a, b, c), t in zip(grid, y, strict=True)))
    out = run_training(TrainOptions(data=str(path), inputs=INPUTS, target="FKZ_N"))
    assert not out.candidate.is_baseline
    best_baseline = min(s.rmse for s in out.scores if s.candidate.is_baseline)
    assert out.cv is not None and out.cv.rmse < best_baseline / 2


def test_row_space_solve_gives_the_normal_equations_solution(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # the source's [4 3 4] first-order grid: 192 consequents for 48 rows, solved as a
    # 48 x 48 kernel system; the same steps as the 192 x 192 normal equations
    x, y = friction()
    init = genfis_grid(x, [4, 3, 4], "gbellmf", 1)
    masks = np.stack([x[:, 0] != 500, np.ones(len(y), dtype=bool)]).astype(float)
    runs = {}
    for dual in (True, False):
        original = lm._Problem.__init__

        def init_hook(self, *a, _dual=dual, _orig=original, **k):  # type: ignore[no-untyped-def]
            _orig(self, *a, **k)
            self.dual = _dual and self.dual

        monkeypatch.setattr(lm._Problem, "__init__", init_hook)
        res = lm.train_batch([init.copy(), init.copy()], x, y, masks, 4, ridge=1e-4)
        monkeypatch.setattr(lm._Problem, "__init__", original)
        assert res is not None
        runs[dual] = res
    for a, b in zip(runs[True], runs[False], strict=True):
        assert np.allclose(a.train_rmse, b.train_rmse, rtol=1e-6, atol=1e-9)
        assert np.allclose(a.model.predict(x), b.model.predict(x), rtol=1e-7, atol=1e-6)


def test_batched_fuzzy_cmeans_finds_scikit_fuzzys_clusters() -> None:
    import skfuzzy
    from guidelube_tools.anfis.init import fuzzy_cmeans

    x, _ = friction()
    z = (x - x.min(axis=0)) / (x.max(axis=0) - x.min(axis=0))
    parts = [z, z[x[:, 0] != 500], z[x[:, 1] != 1.0]]
    for clusters in (4, 8):
        ours = fuzzy_cmeans(parts, clusters, seed=0)
        for part, u in zip(parts, ours, strict=True):
            _, ref, *_ = skfuzzy.cluster.cmeans(part.T, clusters, 2.0, error=1e-6, maxiter=500, seed=0)
            assert np.allclose(u, ref, atol=1e-6)


@pytest.mark.parametrize("mf_type", ["gbellmf", "gaussmf"])
def test_lm_keeps_every_mf_live_on_its_range(mf_type) -> None:  # type: ignore[no-untyped-def]
    # a narrow MF pushed off the range (seen at a million rows: peak 1e-24, a file the box
    # refuses as dead) is pulled back until it reaches LIVE_PEAK at the range's edge
    from guidelube_tools.anfis.mfs import LIVE_PEAK

    if mf_type == "gbellmf":
        params = np.array([[[0.01, 20.0, 1.4], [0.02, 3.0, -0.45], [0.3, 2.0, 0.5]]])
    else:
        params = np.array([[[0.01, 1.45], [0.02, -0.4], [0.3, 0.5]]])
    lm.clamp(mf_type, params)
    edge = np.clip(params[0, :, -1], 0.0, 1.0)  # the range's point nearest each centre
    mu = lm.mf_eval(mf_type, edge, params)[0]  # (N=3 points, m=3 MFs): take the diagonal
    assert np.all(np.diag(mu) >= LIVE_PEAK * (1 - 1e-9))
    assert params[0, 2, -1] == 0.5  # a live MF is left where it is


def test_training_domain_rows_are_numpys_distinct_rows_on_grid_and_continuous_data() -> None:
    from guidelube_tools.anfis.trainer import _unique_rows

    rng = np.random.default_rng(5)
    grid = rng.integers(0, 4, (20_000, 3)) * np.array([250.0, 0.5, 0.1]) + [250, 0.5, 0.1]
    assert np.array_equal(_unique_rows(grid), np.unique(grid, axis=0))
    cont = rng.uniform(0, 1, (3000, 3))
    assert np.array_equal(_unique_rows(cont), np.unique(cont, axis=0))
    # continuous data beyond the file's 4096 points: rounded to 1/64 of each span
    dom = training_domain(rng.uniform(0, 1, (50_000, 3)), ["a", "b", "c"])
    pts = np.array(dom["points"])
    assert len(pts) == 4096 and len(np.unique(pts, axis=0)) == 4096


def _search(race: bool):  # type: ignore[no-untyped-def]
    from guidelube_tools.anfis import select as sel

    x, y = friction()
    return sel.select(sel.default_candidates(x), x, y, folds=8, epochs=10, seed=0,
                      names=INPUTS, race=race)


def test_racing_stops_only_setups_twice_behind_the_best_and_changes_no_score_nor_the_choice() -> None:
    # racing (the default search) only leaves out the later iteration counts of set-ups
    # that were over RACE_FACTOR x the best after RACE_AFTER iterations; every score it
    # keeps is the unraced search's, to the bit, and the choice is the same
    from guidelube_tools.anfis.select import RACE_AFTER, RACE_FACTOR

    full, raced = _search(False), _search(True)
    every = {s.candidate: s for s in full.scores}
    kept = {s.candidate: s for s in raced.scores}
    assert set(kept) < set(every)
    for cand, s in kept.items():
        assert s.rmse == every[cand].rmse and s.random is not None
        assert np.array_equal(s.random.predicted, every[cand].random.predicted)
    assert raced.best.candidate == full.best.candidate
    # the raced set-ups: exactly those whose best of the first counts was over the factor
    best_baseline = min(s.rmse for s in full.scores if s.candidate.is_baseline)
    assert raced.raced
    for cand in {c.with_iterations(0) for c in every if not c.is_baseline}:
        early = min(every[cand.with_iterations(k)].rmse for k in range(1, RACE_AFTER + 1))
        later = [cand.with_iterations(k) for k in (5, 10)]
        if cand in raced.raced:
            assert early > RACE_FACTOR * best_baseline
            assert not any(c in kept for c in later)
        else:
            assert all(c in kept for c in later)
    # on these data the baselines are scored first and stay the best so far: every set-up
    # more than the factor behind them is raced
    assert len(raced.raced) == sum(
        min(every[c.with_iterations(k)].rmse for k in range(1, RACE_AFTER + 1)) > RACE_FACTOR * best_baseline
        for c in {c.with_iterations(0) for c in every if not c.is_baseline})


def test_a_search_the_user_narrowed_is_not_raced() -> None:
    # the source's grid (far behind the baselines: raced in the default search) asked for
    # with --mfs is scored at every iteration count
    out = run_training(TrainOptions(data=str(DATA / "table_4_6_friction.csv"), inputs=INPUTS,
                                    target="FKZ_N", mfs=[4, 3, 4], order=0, ridge=1e-9,
                                    mf_type="gbellmf", folds=4))
    counts = sorted(s.candidate.iterations for s in out.scores if not s.candidate.is_baseline)
    assert counts == [1, 2, 3, 5, 10]
    assert out.metrics["setups_raced"] == 0 and not any("racing" in n for n in out.notes)


def test_the_gate_leaves_out_the_fuzzy_search_on_the_source_data_and_says_so() -> None:
    # the source's friction table: the probes are 1.57x the power law, over GATE_FACTOR
    out = run_training(TrainOptions(data=str(DATA / "table_4_6_friction.csv"), inputs=INPUTS,
                                    target="FKZ_N"))
    probes = [s for s in out.scores if not s.candidate.is_baseline]
    assert len(probes) == 3 and all(s.candidate.iterations == 1 for s in probes)
    assert min(s.rmse for s in probes) > GATE_FACTOR * out.scores[0].rmse
    assert out.metrics["setups"] == 7 and out.metrics["setups_gated"] == 39
    assert any("39 fuzzy set-ups not searched" in n and "--search full" in n for n in out.notes)
    assert out.fis.provenance.options["search"] == "auto"
    # --search full: every fuzzy set-up, the same model
    full = run_training(TrainOptions(data=str(DATA / "table_4_6_friction.csv"), inputs=INPUTS,
                                     target="FKZ_N", full_search=True))
    assert full.metrics["setups_gated"] == 0 and full.metrics["setups"] == 43
    assert full.fis.provenance.options["search"] == "full"
    assert full.metrics["setup"] == out.metrics["setup"]
    assert full.fis.rules == out.fis.rules and full.fis.inputs == out.fis.inputs


def test_default_training_reports_the_raced_setups() -> None:
    out = run_training(TrainOptions(data=str(DATA / "table_4_6_friction.csv"), inputs=INPUTS,
                                    target="FKZ_N", full_search=True))
    assert out.metrics["setups"] == 43 and out.metrics["setups_raced"] > 0
    assert out.metrics["setups_searched"] == len(out.scores) < 199
    assert any(f"{out.metrics['setups_raced']} of the 39 fuzzy set-ups stopped" in n for n in out.notes)
    assert "among 43 set-ups" in (out.fis.description or "")
    assert out.fis.provenance.options["racing"] is True
    # --no-racing: every set-up at every count (no gate either), the same choice, and the
    # file says so
    full = run_training(TrainOptions(data=str(DATA / "table_4_6_friction.csv"), inputs=INPUTS,
                                     target="FKZ_N", racing=False))
    assert full.metrics["setups_searched"] == 199 and full.metrics["setups_raced"] == 0
    assert not any("racing" in n for n in full.notes)
    assert full.fis.provenance.options["racing"] is False
    assert full.metrics["setup"] == out.metrics["setup"]
    assert full.fis.rules == out.fis.rules and full.fis.inputs == out.fis.inputs


def test_models_stopped_in_a_batch_leave_it_and_keep_their_own_results() -> None:
    # models pruned at iteration 2 (and so leaving the batch) end as if trained 2
    # iterations alone; the others as if trained alone to the end: trace, history, models
    x, y = friction()
    init = genfis_grid(x, [2, 2, 2], "gaussmf", 1)
    masks = np.stack([x[:, 0] != 500, x[:, 1] != 1.0, x[:, 2] != 0.25,
                      np.ones(len(y), dtype=bool)]).astype(float)
    ridges = np.array([1e-4, 1e-4, 1e-1, 1e-9])
    stop_at_2 = np.array([True, False, True, False])

    def prune(it, trace):  # type: ignore[no-untyped-def]
        return stop_at_2 if it == 2 else None

    trace: dict[int, np.ndarray] = {}
    batch = lm.train_batch([init.copy() for _ in masks], x, y, masks, 6, ridge=ridges,
                           trace=trace, prune=prune)
    assert batch is not None
    for k in range(len(masks)):
        alone_trace: dict[int, np.ndarray] = {}
        alone = lm.train_batch([init.copy()], x, y, masks[k:k + 1], 2 if stop_at_2[k] else 6,
                               ridge=ridges[k], trace=alone_trace)
        assert alone is not None
        assert np.allclose(batch[k].model.predict(x), alone[0].model.predict(x), rtol=1e-9)
        n = len(alone[0].train_rmse)
        assert np.allclose(batch[k].train_rmse[:n], alone[0].train_rmse, rtol=1e-9)
        assert all(v == batch[k].train_rmse[n - 1] for v in batch[k].train_rmse[n:])
        for it, pred in trace.items():
            assert np.allclose(pred[k], alone_trace[min(it, max(alone_trace))][0], rtol=1e-9)


def test_memberships_by_distinct_level_are_the_row_by_row_ones(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # grid data evaluate each input's MFs once a level and gather them to the rows: the
    # same numbers, to the bit, as row by row (bell and Gaussian, trace and models)
    x, y = friction()
    masks = np.stack([x[:, 0] != 500, np.ones(len(y), dtype=bool)]).astype(float)
    for mf_type in ("gbellmf", "gaussmf"):
        init = genfis_grid(x, [3, 2, 2], mf_type, 1)
        runs = []
        for levels in (True, False):
            if not levels:
                monkeypatch.setattr(lm._Levels, "of", staticmethod(lambda z: None))
            trace: dict[int, np.ndarray] = {}
            res = lm.train_batch([init.copy() for _ in masks], x, y, masks, 5,
                                 ridge=1e-4, trace=trace, trace_at={1, 3})
            assert res is not None
            runs.append((res, trace))
            monkeypatch.undo()
        assert lm._Levels.of(lm._Normalised(x, init)[0:len(y)]) is not None  # grid data
        (a, ta), (b, tb) = runs
        assert sorted(ta) == sorted(tb) and {1, 3} <= set(ta)
        assert all(np.array_equal(ta[k], tb[k]) for k in ta)
        for p, q in zip(a, b, strict=True):
            assert p.train_rmse == q.train_rmse
            assert np.array_equal(p.model.predict(x), q.model.predict(x))


def test_a_large_plain_fit_starts_from_nested_subsamples_and_ends_no_worse_than_cold(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # the warm start (lm.WARM_START_ROWS), shrunk so that 6,000 rows are "many": the first
    # full-data iteration starts near the cold start's end, the end is no worse, the same
    # seed gives the same model, and the CV's weighted folds never warm-start
    monkeypatch.setattr(lm, "WARM_START_ROWS", 80)
    monkeypatch.setattr(lm, "WARM_START_MIN_ROWS", 640)
    assert lm.warm_start_sizes(6000) == [80, 640] and lm.warm_start_sizes(639) == []
    rng = np.random.default_rng(4)
    x = rng.uniform(0, 1, (6000, 3))
    y = 10 * np.sin(3 * x[:, 0]) + 5 * x[:, 1] ** 2 + 3 * x[:, 2] + rng.normal(0, 0.3, 6000)
    init = genfis_grid(x, [3, 3, 2], "gbellmf", 1)
    cold = lm.train_batch([init.copy()], x, y, None, 4, ridge=1e-9, warm_start=False)
    warm = lm.train_batch([init.copy()], x, y, None, 4, ridge=1e-9)
    again = lm.train_batch([init.copy()], x, y, None, 4, ridge=1e-9)
    assert cold is not None and warm is not None and again is not None
    assert len(warm[0].train_rmse) == 4  # the iterations on all rows, as asked
    assert warm[0].train_rmse[0] < cold[0].train_rmse[1]  # iteration 1 beats cold's 2nd
    assert warm[0].train_rmse[-1] <= cold[0].train_rmse[-1] * (1 + 1e-4)
    assert np.allclose(warm[0].model.predict(x), again[0].model.predict(x), rtol=1e-12)
    folds = np.ones((1, 6000))
    weighted = lm.train_batch([init.copy()], x, y, folds, 4, ridge=1e-9)
    assert weighted is not None
    assert np.allclose(weighted[0].model.predict(x), cold[0].model.predict(x), rtol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_distinct_and_quantiles_equal_numpys_to_the_bit(seed: int) -> None:
    # the trainer's np.unique and np.quantile without numpy.ma (anfis/data.py)
    from guidelube_tools.anfis.data import distinct, quantiles

    rng = np.random.default_rng(seed)
    for n in (1, 2, 3, 48, 124, 5000):
        a = rng.normal(size=n) * rng.uniform(0.1, 1e3)
        qs = np.concatenate([[0.0, 0.5, 0.9, 0.95, 1.0], rng.uniform(0, 1, 5)])
        assert np.array_equal(quantiles(a, qs), np.quantile(a, qs))
        levels = np.round(a, 1)
        assert np.array_equal(distinct(levels), np.unique(levels))


def test_batched_baseline_continuations_equal_the_fold_by_fold_fit() -> None:
    # the search's baselines in one batched solve (baselines.continuations) against the
    # closed form fitted fold by fold, on the source's folds and on a fold that leaves one
    # input a single level (no span: the batch falls back to the fold's own fit)
    from guidelube_tools.anfis.baselines import continuation, continuations
    from guidelube_tools.anfis.select import extrapolation_folds, make_folds

    data = read_dataset(str(DATA / "table_5_1_current.csv"), INPUTS, "IZ_A")
    random, grouped = make_folds(data.x, INPUTS, 8, 0)
    trains = [f.train for f in [*random, *grouped, *extrapolation_folds(data.x, INPUTS, 0)]]
    trains.append(data.x[:, 1] == data.x[:, 1].min())  # one level of depth: span 0
    for name in ("linear", "quadratic", "power", "power_pairs"):
        with np.errstate(all="ignore"):
            batch = continuations(name, data.x, data.y, np.stack(trains))
            alone = np.stack([continuation(name, data.x[t], data.y[t], data.x)
                              for t in trains[:-1]])
        assert np.allclose(batch[:-1], alone, rtol=1e-6, atol=1e-9), name
        assert not np.isfinite(batch[-1]).all()  # that fold scores inf, the search goes on
