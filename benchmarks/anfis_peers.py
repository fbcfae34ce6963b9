"""One benchmark job, run in a child process by anfis_bench.py, so that each run's peak
memory (ru_maxrss) is its own and a hung or crashing peer cannot take the benchmark down.

    python anfis_peers.py JOB.json      prints one JSON line with the measurements

Our trainer runs under the project's .venv; the peer packages under a separate venv
(never the project's). A job: {"impl", "task": "fit" | "scale", "x", "y" (.npy paths),
"mfs", "epochs", "folds" (test-index lists, for "fit"), "batch" (peers' mini-batch)}.
"""

from __future__ import annotations

import json
import math
import resource
import statistics
import sys
import time
import traceback
import warnings
from typing import Any

import numpy as np

warnings.filterwarnings("ignore")


def cpu_s() -> float:
    """CPU seconds of this process (user + system): on a machine shared with other jobs
    this moves far less than wall time, so the ratios are taken on it."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


# --- adapters: fit(X, y, mfs, epochs, batch) -> predict(X) callable --------------------

def fit_ours(x: np.ndarray, y: np.ndarray, mfs: list[int], epochs: int, batch: int) -> Any:
    from guidelube_tools.anfis.hybrid import train
    from guidelube_tools.anfis.init import genfis_grid

    c0 = cpu_s()
    history: list[list[float]] = []  # [epoch, train RMSE, CPU s since the start of fit]

    def on_epoch(epoch: int, train_rmse: float, check_rmse: float | None) -> None:
        history.append([epoch, train_rmse, cpu_s() - c0])

    res = train(genfis_grid(x, mfs, "gbellmf", 1), x, y, epochs, ridge=1e-9, on_epoch=on_epoch)
    return res.model.predict, {"setup": f"{mfs} gbellmf order 1, hybrid LSE + GD (MATLAB rule)",
                               "history": history}


def fit_anfis_0_3_1(x: np.ndarray, y: np.ndarray, mfs: list[int], epochs: int, batch: int) -> Any:
    import anfis  # noqa: F401  (fails on Python 3: see the results)

    raise RuntimeError("imported, but no adapter written")


def fit_toolbox(x: np.ndarray, y: np.ndarray, mfs: list[int], epochs: int, batch: int) -> Any:
    from anfis_toolbox import ANFISRegressor

    note = ""
    config = {i: {"n_mfs": m} for i, m in enumerate(mfs)}
    try:
        model = ANFISRegressor(inputs_config=config, mf_type="bell", optimizer="hybrid",
                               epochs=epochs, verbose=False, random_state=0)
        model.fit(x, y)
    except ValueError as exc:
        if len(set(mfs)) == 1:
            raise
        # its hybrid trainer stacks the MF layers into one array: unequal counts fail
        note = f"{mfs} failed ({exc}); ran {[max(mfs)] * len(mfs)}"
        model = ANFISRegressor(n_mfs=max(mfs), mf_type="bell", optimizer="hybrid",
                               epochs=epochs, verbose=False, random_state=0)
        model.fit(x, y)
    return (lambda xx: np.asarray(model.predict(xx)).ravel()), {
        "setup": "bell MFs, optimizer='hybrid', full batch", "note": note}


def fit_xanfis(x: np.ndarray, y: np.ndarray, mfs: list[int], epochs: int, batch: int) -> Any:
    from xanfis import AnfisRegressor

    rules = int(math.prod(mfs))
    model = AnfisRegressor(num_rules=rules, mf_class="GBell", epochs=epochs,
                           batch_size=min(batch, len(y)), early_stopping=False,
                           valid_rate=None, verbose=False, seed=0)
    model.fit(x, y)
    return (lambda xx: np.asarray(model.predict(xx)).ravel()), {
        "setup": f"{rules} rules (its own rule-per-MF structure, no grid), GBell, classic "
                 f"hybrid (LSE per mini-batch + Adam), batch {min(batch, len(y))}"}


def fit_sanfis(x: np.ndarray, y: np.ndarray, mfs: list[int], epochs: int, batch: int) -> Any:
    import torch
    from sanfis import SANFIS

    torch.manual_seed(0)
    mean, std = x.mean(axis=0), x.std(axis=0)
    xs = (x - mean) / std
    membfuncs = []
    for i, m in enumerate(mfs):
        lo, hi = float(xs[:, i].min()), float(xs[:, i].max())
        half = (hi - lo) / (2 * max(1, m - 1))
        membfuncs.append({"function": "bell", "n_memb": m, "params": {
            "c": {"value": np.linspace(lo, hi, m).tolist(), "trainable": True},
            # sanfis's bell is 1 / (1 + ((x - c)^2 / a)^b): a is a squared width
            "a": {"value": [half * half] * m, "trainable": True},
            "b": {"value": [2.0] * m, "trainable": True}}})
    model = SANFIS(membfuncs=membfuncs, n_input=x.shape[1], scale="Std")
    xt = torch.tensor(x, dtype=torch.float32)
    yt = torch.tensor(y, dtype=torch.float32).reshape(-1, 1)
    opt = torch.optim.Adam(model.parameters(), lr=0.005)
    b = min(batch, len(y))
    model.fit([xt, yt], [xt, yt], optimizer=opt, loss_function=torch.nn.MSELoss(),
              batch_size=b, epochs=epochs, patience=10**9, disable_output=True)

    def predict(xx: np.ndarray) -> np.ndarray:
        return model.predict(torch.tensor(xx, dtype=torch.float32)).numpy().ravel()

    return predict, {"setup": f"grid {mfs} bell, Adam lr 0.005 (gradient only, no LSE), batch {b}"}


IMPORTS = {"ours": ["guidelube_tools.anfis.hybrid", "guidelube_tools.anfis.init"],
           "anfis": ["anfis"], "anfis-toolbox": ["anfis_toolbox"], "xanfis": ["xanfis"],
           "sanfis": ["torch", "sanfis"], "torch": ["torch"]}


def import_first(impl: str) -> None:
    """Import the package before the clock starts: torch alone takes seconds to import,
    which is not training time."""
    import importlib

    for name in IMPORTS[impl]:
        importlib.import_module(name)


ADAPTERS = {"ours": fit_ours, "anfis": fit_anfis_0_3_1, "anfis-toolbox": fit_toolbox,
            "xanfis": fit_xanfis, "sanfis": fit_sanfis}


def errors(y: np.ndarray, pred: np.ndarray) -> tuple[float, float]:
    e = pred - y
    return float(np.sqrt(np.mean(e * e))), float(np.mean(np.abs(e / y)) * 100)


def time_predictions(predict: Any, x: np.ndarray, out: dict[str, Any]) -> None:
    rng = np.random.default_rng(1)
    lo, hi = x.min(axis=0), x.max(axis=0)
    one = x[:1].copy()
    predict(one)  # warm-up
    single = []
    for _ in range(50):
        t0 = time.perf_counter()
        predict(one)
        single.append(time.perf_counter() - t0)
    out["predict_1_us"] = statistics.median(single) * 1e6
    batch = lo + rng.random((10_000, x.shape[1])) * (hi - lo)
    runs = []
    for _ in range(3):
        t0 = time.perf_counter()
        predict(batch)
        runs.append(time.perf_counter() - t0)
    out["predict_10k_ms"] = min(runs) * 1e3


def run_fit(job: dict[str, Any], out: dict[str, Any]) -> None:
    x, y = np.load(job["x"]), np.load(job["y"])
    fit = ADAPTERS[job["impl"]]
    import_first(job["impl"])
    t0, c0 = time.perf_counter(), cpu_s()
    predict, info = fit(x, y, job["mfs"], job["epochs"], job["batch"])
    out["train_s"], out["train_cpu_s"] = time.perf_counter() - t0, cpu_s() - c0
    out.update(info)
    pred = predict(x)
    out["finite"] = bool(np.all(np.isfinite(pred)))
    out["train_rmse"], out["train_mape_pct"] = errors(y, pred)
    time_predictions(predict, x, out)
    oof = np.empty_like(y)
    cv_start = time.perf_counter()
    for k, test in enumerate(job["folds"]):
        # a peer that needs minutes per fit would eat the whole benchmark: stop the CV
        # when the next fold would pass the budget, and say so
        spent = time.perf_counter() - cv_start
        if k and spent / k * (k + 1) > job.get("cv_budget_s", 1e9):
            out["cv_note"] = f"CV stopped after {k} of {len(job['folds'])} folds ({spent:.0f} s)"
            return
        mask = np.zeros(len(y), dtype=bool)
        mask[test] = True
        p, _ = fit(x[~mask], y[~mask], job["mfs"], job["epochs"], job["batch"])
        oof[mask] = p(x[mask])
    out["cv_rmse"], out["cv_mape_pct"] = errors(y, oof)
    out["cv_finite"] = bool(np.all(np.isfinite(oof)))


def run_scale(job: dict[str, Any], out: dict[str, Any]) -> None:
    x, y = np.load(job["x"]), np.load(job["y"])
    fit = ADAPTERS[job["impl"]]
    out["rows"] = int(len(y))
    import_first(job["impl"])
    out["rss_before_mb"] = rss_mb()
    t0, c0 = time.perf_counter(), cpu_s()
    predict, info = fit(x, y, job["mfs"], job["epochs"], job["batch"])
    out["train_s"], out["train_cpu_s"] = time.perf_counter() - t0, cpu_s() - c0
    out.update(info)
    sample = slice(0, min(len(y), 100_000))
    pred = predict(x[sample])
    out["finite"] = bool(np.all(np.isfinite(pred)))
    out["train_rmse"], _ = errors(y[sample], pred)


# --- learning curves (anfis_speed.py): training RMSE against CPU seconds ----------------
#
# A curve job may carry "target" (stop once the training RMSE on all rows is at or below
# it), "budget_s" (stop after this much training CPU) and "epochs" (at most this many).
# Evaluation on all rows is never counted in a peer's time; ours has none to exclude (its
# error on all rows is a by-product of the least squares it solves on all rows).

def curve_ours_lm(x: np.ndarray, y: np.ndarray, job: dict[str, Any]) -> dict[str, Any]:
    from guidelube_tools.anfis import lm
    from guidelube_tools.anfis.init import genfis_grid

    warm = job.get("warm_start", True)
    c0 = cpu_s()
    history: list[list[float]] = []
    model = genfis_grid(x, job["mfs"], "gbellmf", 1)
    res = lm.train_batch([model], x, y, None, job["epochs"], ridge=1e-9, warm_start=warm,
                         on_iteration=lambda it, r, c: history.append([it, r, cpu_s() - c0]))
    assert res is not None
    start = ("premise first fitted on seeded nested subsamples (lm.WARM_START_ROWS)" if warm
             else "from the grid's initial premise (the trainer before the warm start)")
    return {"setup": f"{job['mfs']} gbellmf order 1, Levenberg-Marquardt + LSE (variable "
                     f"projection), {job['epochs']} iterations, {start}", "history": history}


def curve_ours_matlab(x: np.ndarray, y: np.ndarray, job: dict[str, Any]) -> dict[str, Any]:
    _, info = fit_ours(x, y, job["mfs"], job["epochs"], 0)
    return info


def _rmse(y: np.ndarray, pred: Any) -> float:
    e = np.asarray(pred, dtype=np.float64).ravel() - y
    return float(np.sqrt(np.mean(e * e)))


class _Stop(Exception):
    """Raised out of a peer's own training loop: target reached, budget spent, diverged."""


class Checkpoints:
    """A peer's training CPU (evaluation excluded) and its RMSE on all rows every `every`
    optimiser steps and at every epoch's end; stops its loop at the job's limits."""

    def __init__(self, job: dict[str, Any], evaluate: Any, steps_per_epoch: int,
                 checks_per_epoch: int = 1) -> None:
        self.evaluate, self.per_epoch = evaluate, max(1, steps_per_epoch)
        self.every = max(1, -(-self.per_epoch // max(1, checks_per_epoch)))
        self.target = job.get("target", -1.0)
        self.budget = job.get("budget_s", 1e9)
        self.max_epochs = job["epochs"]
        self.history: list[list[float]] = []
        self.steps, self.spent, self.t0 = 0, 0.0, cpu_s()
        self.stopped = ""

    def wrap(self, optimiser: Any) -> Any:
        step = optimiser.step

        def counted(*args: Any, **kwargs: Any) -> Any:
            out = step(*args, **kwargs)
            self.steps += 1
            if self.steps % self.every == 0 or self.steps % self.per_epoch == 0:
                self.check(self.steps / self.per_epoch)
            return out

        optimiser.step = counted
        return optimiser

    def check(self, epoch: float) -> None:
        self.spent += cpu_s() - self.t0
        rmse = self.evaluate()
        self.history.append([round(epoch, 4), rmse, self.spent])
        if rmse != rmse or rmse == float("inf"):
            self.stopped = "diverged (NaN)"
        elif rmse <= self.target:
            self.stopped = "target reached"
        elif self.spent > self.budget:
            self.stopped = f"budget {self.budget:g} CPU s spent"
        elif epoch >= self.max_epochs:
            self.stopped = f"{self.max_epochs} epochs done"
        if self.stopped:
            raise _Stop(self.stopped)
        self.t0 = cpu_s()


def curve_sanfis(x: np.ndarray, y: np.ndarray, job: dict[str, Any]) -> dict[str, Any]:
    import torch
    from sanfis import SANFIS

    torch.manual_seed(0)
    mfs, batch, lr = job["mfs"], job["batch"], job.get("lr", 0.005)
    mean, std = x.mean(axis=0), x.std(axis=0)
    xs = (x - mean) / std
    membfuncs = []
    for i, m in enumerate(mfs):
        lo, hi = float(xs[:, i].min()), float(xs[:, i].max())
        half = (hi - lo) / (2 * max(1, m - 1))
        membfuncs.append({"function": "bell", "n_memb": m, "params": {
            "c": {"value": np.linspace(lo, hi, m).tolist(), "trainable": True},
            "a": {"value": [half * half] * m, "trainable": True},
            "b": {"value": [2.0] * m, "trainable": True}}})
    # scale="Std": sanfis standardises its inputs (and target) itself, what it expects
    model = SANFIS(membfuncs=membfuncs, n_input=x.shape[1], scale="Std")
    xt = torch.tensor(x, dtype=torch.float32)
    yt = torch.tensor(y, dtype=torch.float32).reshape(-1, 1)
    steps = -(-len(y) // batch)
    def evaluate() -> float:
        # its predict in one forward pass (predict itself concatenates 1,000-row batches
        # one by one, quadratic in the rows), through its own scaler
        with torch.no_grad():
            sc = model.scaler
            out = model(sc.transform_S(xt), sc.transform_X(xt))
            return _rmse(y, sc.transform_y(out, inverse=True).numpy())

    ck = Checkpoints(job, evaluate, steps, job.get("checks_per_epoch", 4))
    opt = ck.wrap(torch.optim.Adam(model.parameters(), lr=lr))
    # its own fit loop, stopped from the optimiser's step; its per-epoch validation on 2
    # rows only (the RMSE on all rows is the checkpoints', outside the time)
    try:
        model.fit([xt, yt], [xt[:2], yt[:2]], optimizer=opt, loss_function=torch.nn.MSELoss(),
                  batch_size=batch, epochs=10**6, patience=10**9, disable_output=True)
    except _Stop:
        pass
    return {"setup": f"grid {mfs} bell, Adam lr {lr}, batch {batch}, inputs standardised "
                     "(its scale='Std')", "history": ck.history, "stopped": ck.stopped}


def curve_jfpower(x: np.ndarray, y: np.ndarray, job: dict[str, Any]) -> dict[str, Any]:
    import torch
    from torch.utils.data import DataLoader, TensorDataset

    sys.path.insert(0, job["jfpower_path"])
    if not hasattr(torch, "gels"):
        # its ConsequentLayer.fit_coeff calls torch.gels (removed from torch); the same
        # least squares through today's API, so the peer runs unchanged
        def gels(b: Any, a: Any) -> Any:
            # normal equations in double: torch.linalg.lstsq's default driver refuses
            # these 100,000-row float32 systems ("Argument 4 has illegal value")
            a64, b64 = a.double(), b.double()
            sol = torch.linalg.solve(a64.T @ a64, a64.T @ b64)
            return sol.to(a.dtype), None

        torch.gels = gels  # type: ignore[attr-defined]
    import anfis as jf_anfis  # noqa: E402  (jfpower/anfis-pytorch, outside the repo)
    from membership import make_bell_mfs  # noqa: E402

    torch.manual_seed(0)
    mfs, batch = job["mfs"], job["batch"]
    mean, std = x.mean(axis=0), x.std(axis=0)
    xs = (x - mean) / std  # z-scored: its MFs and SGD step expect unit-scale inputs
    invardefs = []
    for i, m in enumerate(mfs):
        lo, hi = float(xs[:, i].min()), float(xs[:, i].max())
        half = (hi - lo) / (2 * max(1, m - 1))
        invardefs.append((f"x{i}", make_bell_mfs(half, 2, np.linspace(lo, hi, m).tolist())))
    model = jf_anfis.AnfisNet("bench", invardefs, ["y"])
    xt = torch.tensor(xs, dtype=torch.float32)
    yt = torch.tensor(y, dtype=torch.float32).reshape(-1, 1)
    data = DataLoader(TensorDataset(xt, yt), batch_size=batch, shuffle=True)
    if job.get("optimiser") == "adam":
        opt = torch.optim.Adam(model.parameters(), lr=job.get("lr", 0.01))
    else:  # its train_anfis default
        opt = torch.optim.SGD(model.parameters(), lr=1e-4, momentum=0.99)
    crit = torch.nn.MSELoss(reduction="sum")

    def evaluate() -> float:
        with torch.no_grad():
            return _rmse(y, model(xt).numpy())

    # its consequents are refitted once an epoch (below), so an epoch's end is the only
    # point where its model is what its method makes
    ck = Checkpoints(job, evaluate, 1)
    try:
        for epoch in range(1, 10**6):
            # train_anfis_with's epoch, without its prints: mini-batch steps, then LSE on all
            for xb, yb in data:
                loss = crit(model(xb), yb)
                opt.zero_grad()
                loss.backward()
                opt.step()
            with torch.no_grad():
                model.fit_coeff(xt, yt)
            ck.check(epoch)
    except _Stop:
        pass
    how = (f"Adam lr {job.get('lr', 0.01)}" if job.get("optimiser") == "adam"
           else "its default SGD lr 1e-4 momentum 0.99")
    return {"setup": f"grid {mfs} bell, hybrid (LSE on all rows per epoch) + {how}, sum loss, "
                     f"batch {batch}, inputs z-scored", "history": ck.history,
            "stopped": ck.stopped}


def curve_xanfis(x: np.ndarray, y: np.ndarray, job: dict[str, Any]) -> dict[str, Any]:
    from xanfis import AnfisRegressor

    if job.get("scale") == "minmax":  # [0, 1], which its initialisation expects
        lo, hi = x.min(axis=0), x.max(axis=0)
        xs = (x - lo) / (hi - lo)
    else:  # z-scored (it does not scale its inputs itself)
        xs = (x - x.mean(axis=0)) / x.std(axis=0)
    rules = int(math.prod(job["mfs"]))
    batch, lr = job["batch"], job.get("lr", 0.001)
    steps = -(-len(y) // batch)
    holder: dict[str, Any] = {}
    ck = Checkpoints(job, lambda: _rmse(y, holder["m"].predict(xs)), steps,
                     job.get("checks_per_epoch", 4))

    class Timed(AnfisRegressor):  # type: ignore[misc, valid-type]
        def build_model(self) -> None:
            super().build_model()
            ck.wrap(self.optimizer)

    model = Timed(num_rules=rules, mf_class="GBell", epochs=10**6, batch_size=batch,
                  optim="Adam", optim_params={"lr": lr}, early_stopping=False,
                  valid_rate=None, verbose=False, seed=0)
    holder["m"] = model
    try:
        model.fit(xs, y)
    except _Stop:
        pass
    return {"setup": f"{rules} rules (its rule-per-MF structure), GBell, its hybrid (LSE on "
                     f"each mini-batch + Adam lr {lr}), batch {batch}, inputs "
                     f"{'in [0, 1]' if job.get('scale') == 'minmax' else 'z-scored'}",
            "history": ck.history, "stopped": ck.stopped}


CURVES = {"ours-lm": curve_ours_lm, "ours-matlab": curve_ours_matlab, "sanfis": curve_sanfis,
          "jfpower": curve_jfpower, "xanfis": curve_xanfis}


def run_curve(job: dict[str, Any], out: dict[str, Any]) -> None:
    x, y = np.load(job["x"]), np.load(job["y"])
    out["rows"] = int(len(y))
    impl = job["impl"]
    import_first({"ours-lm": "ours", "ours-matlab": "ours", "jfpower": "torch"}.get(impl, impl))
    out["rss_before_mb"] = rss_mb()
    out.update(CURVES[impl](x, y, job))


def main() -> int:
    job = json.loads(open(sys.argv[1]).read())
    out: dict[str, Any] = {"impl": job["impl"], "task": job["task"]}
    try:
        if job["task"] == "fit":
            run_fit(job, out)
        elif job["task"] == "curve":
            run_curve(job, out)
        else:
            run_scale(job, out)
        out["status"] = "ok"
    except BaseException as exc:  # a failing peer is a result, not a crash of the benchmark
        out["status"] = "failed"
        out["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        out["where"] = traceback.format_exc().strip().splitlines()[-3:]
    out["peak_rss_mb"] = rss_mb()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
