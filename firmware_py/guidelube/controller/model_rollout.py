"""The controller's side of the signed model roll-out (guidelube.rollout does the files).

It runs the `fis-update` and `fis-rollback` commands, counts trial cycles, activates what is
staged between cycles (the pump is off there), records every outcome as an `event/rollout`
(rejections included) and loads the model set the roll-out makes active. The controller
calls it at the end of each completed cycle and swaps in the models it returns.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from guidelube.clock import Clock
from guidelube.config.controller import ModelsConfig
from guidelube.controller.models import ModelSet
from guidelube.errors import GuidelubeError
from guidelube.state import StateStore

SLOTS = ("friction_z", "current_z", "friction_x", "current_x")


class ModelRollout:
    def __init__(self, rollout: Any, store: StateStore, clock: Clock, models: ModelsConfig,
                 config_dir: Path | None,
                 friction_levels_n: tuple[float, ...] | None = None) -> None:
        self.rollout = rollout  # guidelube.rollout.Rollout
        self.store = store
        self.clock = clock
        self.models_cfg = models
        self.config_dir = config_dir
        # the configured levels a rolled-out friction model must span (fis.plausible)
        self.friction_levels_n = friction_levels_n

    def command(self, name: str, args: dict[str, Any]) -> tuple[dict[str, Any], ModelSet | None]:
        """Run fis-update / fis-rollback: (the result, the models to swap in or None)."""
        if name == "fis-update":
            from guidelube.rollout import rejected_outcome
            from guidelube.signing import EnvelopeRejected

            envelope = args.get("envelope", args)
            try:
                outcome = self.rollout.offer(envelope)
            except EnvelopeRejected as exc:
                # refused, nothing staged: the fleet still hears of it as an event, which
                # carries nothing of an unauthenticated envelope but the bounded reason
                self._event(rejected_outcome(exc))
                raise
        elif name == "fis-rollback":
            outcome = self.rollout.rollback(str(args.get("slot", "")))
        else:
            raise GuidelubeError(f"{name}: not a roll-out command")
        self._event(outcome)
        models = self.load_models() if outcome.action == "rolled_back" else None
        return {"ok": outcome.action != "rejected", **outcome.to_event()}, models

    def after_cycle(self, healthy: bool) -> ModelSet | None:
        """A cycle completed: count it for a trial, activate what is staged; the models to
        swap in when anything changed."""
        changed = False
        for o in self.rollout.record_cycle(healthy):
            self._event(o)
            changed = changed or o.action == "reverted"
        for o in self.rollout.apply_staged():  # between cycles: the pump is off here
            self._event(o)
            changed = True
        return self.load_models() if changed else None

    def load_models(self) -> ModelSet:
        overrides = {}
        for slot in SLOTS:
            f = self.rollout.active_file(slot)
            if f is not None:
                overrides[slot] = f
        models = ModelSet.load(self.models_cfg, self.config_dir, overrides,
                               friction_levels_n=self.friction_levels_n)
        now = self.clock.time()
        for slot, v in models.versions().items():
            if "identity" in v:
                self.store.set_model(slot, v["source"], v["identity"], v.get("name"), now)
        return models

    def _event(self, outcome: Any) -> None:
        self.store.record_event("rollout", {"time": self.clock.time(), **outcome.to_event()})
