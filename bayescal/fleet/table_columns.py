"""The columns of the fit-many results table, in order (light: the CLI reads them without loading jax,
to skip a table it wrote before when it lists a folder)."""

from __future__ import annotations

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
