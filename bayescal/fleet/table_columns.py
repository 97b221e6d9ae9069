"""The columns of the fit-many results table, in order, and the row that fills them (light: the CLI reads them
without loading jax, to skip a table it wrote before when it lists a folder)."""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field as dc_field

from bayescal.vocabulary import AXES

OFF_DIAGONAL = [(i, j) for i in range(3) for j in range(3) if i != j]
COLUMNS = (
    ["id", "sensor", "model", "n", "converged", "residual_percent", "coverage"]
    + [f"offset_{a}" for a in AXES] + [f"scale_{a}" for a in AXES]
    + [f"misalignment_{AXES[i]}{AXES[j]}" for i, j in OFF_DIAGONAL]
    + [f"sd_offset_{a}" for a in AXES] + [f"sd_scale_{a}" for a in AXES]
    + [f"sd_misalignment_{AXES[i]}{AXES[j]}" for i, j in OFF_DIAGONAL]
    + ["undetermined", "pass", "reasons", "error"]
)

# the value and sd columns: with fit-many --pool they hold the pooled fit, and unpooled_<column> the board's own
VALUE_COLUMNS = [c for c in COLUMNS if c.startswith(("offset_", "scale_", "misalignment_", "sd_"))]
POOL_COLUMNS = tuple(COLUMNS) + ("shrinkage", "outlier", "outlier_reason") + tuple(f"unpooled_{c}" for c in VALUE_COLUMNS)


@dataclass
class FleetRow:
    """One session's outcome: its calibration, or the error that stopped it; and the verdict."""

    id: str
    calibration: object | None = None  # a Calibration
    error: str | None = None
    failures: list = dc_field(default_factory=list)  # reasons, from bayescal.fleet.limits

    @property
    def passed(self) -> bool:
        return self.error is None and not self.failures

    def record(self) -> dict:
        """The table row: plain str / int / float / bool / None (see :data:`COLUMNS`).

        The LM step count is left out on purpose: where LM stops inside its tolerance depends on
        rounding (hence on how the sensors were batched), so it would make equal tables differ;
        it is in ``calibration.steps``.
        """
        out = dict.fromkeys(COLUMNS)
        out.update({"id": self.id, "pass": self.passed, "reasons": "; ".join(self.failures), "error": self.error})
        cal = self.calibration
        if cal is None:
            return out
        unc = cal.uncertainty
        out.update({"sensor": cal.sensor, "model": cal.model, "n": int(cal.n), "converged": bool(cal.converged),
                    "residual_percent": _f(cal.quality.get("residual_percent")),
                    "coverage": _f(cal.quality.get("coverage")), "undetermined": "; ".join(cal.undetermined)})
        for k, a in enumerate(AXES):
            out[f"offset_{a}"] = _f(cal.offset[k])
            out[f"scale_{a}"] = _f(cal.scale[k])
            out[f"sd_offset_{a}"] = _f(unc["offset"][k])
            out[f"sd_scale_{a}"] = _f(unc["scale"][k])
        for i, j in OFF_DIAGONAL:
            name = f"{AXES[i]}{AXES[j]}"
            out[f"misalignment_{name}"] = _f(cal.misalignment[i, j])
            out[f"sd_misalignment_{name}"] = _f(unc["misalignment"][i, j])
        return out


def _f(x):
    return None if x is None else float(x)
