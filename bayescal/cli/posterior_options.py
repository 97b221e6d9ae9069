"""The posterior options of ``bayescal fit`` (``--samples N``, ``--walkers``, ``--robust``, ``--prior``, ``--chain``,
``--seed``, ``--quiet``): the argparse group and the keyword arguments for :func:`bayescal.fit` /
:func:`bayescal.pair.joint.fit_pair` (:func:`bayescal.posterior.sample.sample`,
:func:`bayescal.pair.posterior.sample_pair`).

Nothing heavy is imported at the top: the parser is built for every command. What checks the options
(a pair's prior file, the netCDF engine, the sample count) loads jax, and is imported when there is
something to check.
"""

from __future__ import annotations

import sys

from bayescal.errors import InputError
from bayescal.files import check_output
from bayescal.posterior.priors import prior_for
from bayescal.vocabulary import ESS_DEFAULT


def add_arguments(p) -> None:
    """The posterior options of ``bayescal fit``."""
    g = p.add_argument_group("posterior (emcee; see bayescal.posterior.sample)",
                             "With --samples N the posterior of every parameter and the noise is sampled: the table "
                             "gains mean, sd, 94% HDI, ess_bulk and r_hat, and the significance of the offset and "
                             "coupling terms.")
    g.add_argument("--samples", type=int, default=None, metavar="N",
                   help="sample the posterior: at most N steps of every walker (a few thousand; the report says "
                        "when more are needed)")
    g.add_argument("--ess", type=float, default=None, metavar="E",
                   help="stop sampling once every parameter has E effective samples (default 400; 0 runs all N "
                        "steps)")
    g.add_argument("--walkers", type=int, default=None, metavar="W", help="emcee walkers (default 2 x dimensions + 4: 24 for 10 parameters, 54 with --sensor both)")
    g.add_argument("--robust", action="store_true",
                   help="Student-t likelihood (nu 4) instead of Gaussian: for outliers such as motion")
    g.add_argument("--prior", default=None, metavar="FILE",
                   help="TOML or JSON prior settings (nominal_scale, scale_sd, coupling_sd, offset_sd, gain_sd, nu); "
                        "they shape the point fit (the posterior mode) too")
    g.add_argument("--prior-from", default=None, metavar="POP",
                   help="the prior of a population file (fit-many --pool --population POP): a board of the same lot "
                        "gets the lot's information instead of the weak defaults (see docs/pool.md)")
    g.add_argument("--chain", default=None, metavar="FILE", help="save the posterior draws as netCDF (ArviZ DataTree)")
    g.add_argument("--seed", type=int, default=0, help="random seed of the sampler (default 0)")
    g.add_argument("--quiet", action="store_true", help="no progress bar (none either when stdout is not a terminal)")


def options_from_args(args) -> dict:
    """Keyword arguments for ``bayescal.fit`` from the parsed options: ``{}`` without ``--samples``."""
    samples = getattr(args, "samples", None)
    if samples is None:
        for flag in ("walkers", "chain", "ess"):
            if getattr(args, flag, None) is not None:
                raise InputError(f"--{flag} needs --samples N", hint="add --samples 2000, for example")
        if getattr(args, "robust", False):
            raise InputError("--robust needs --samples N", hint="add --samples 2000, for example")
        if getattr(args, "prior", None) is None and getattr(args, "prior_from", None) is None:
            return {}
    if args.chain:
        from bayescal.posterior.summary import netcdf_engine  # imports jax: here, not at the top (module docstring)

        check_output(args.chain, inputs=[args.file])
        if not str(args.chain).lower().endswith((".nc", ".netcdf", ".h5", ".hdf5")):
            raise InputError("--chain writes netCDF: give the file a .nc name", path=args.chain)
        netcdf_engine(args.chain)
    if args.prior is not None:
        if getattr(args, "sensor", None) == "both":
            from bayescal.pair.posterior import pair_priors  # imports jax: here, not at the top

            pair_priors(args.prior)  # both sensors' settings, or [accel] and [mag] tables
        else:
            prior_for("accel", args.prior)  # read and check the file now, before the fit
    prior = args.prior
    if getattr(args, "prior_from", None) is not None:
        prior = _population_prior(args)
    if samples is None:  # the priors of the point fit (the MAP estimate) only
        return {"prior": prior}
    from bayescal.posterior.sampler import check_int  # imports jax: here, not at the top

    return {
        "samples": check_int(samples, "samples", 20), "walkers": args.walkers, "robust": bool(args.robust),
        "ess": _ess(getattr(args, "ess", None)),
        "prior": prior, "seed": args.seed, "chain": args.chain,
        "progress": (not args.quiet) and bool(getattr(sys.stdout, "isatty", lambda: False)()),
    }


def _population_prior(args) -> dict:
    """``--prior-from POP``: the population's prior (:func:`bayescal.fleet.pool.prior_of`), checked against
    the sensor, gauge and field of this fit; without ``--model`` the fit takes the population's gauge."""
    from bayescal.fleet import pool

    if args.prior is not None:
        raise InputError("give --prior or --prior-from, not both",
                         hint="--prior-from POP holds the whole prior of a board of the lot")
    sensor = getattr(args, "sensor", None)
    if sensor not in (None, "accel", "mag"):
        raise InputError(f"--prior-from is for one sensor (accel or mag), not --sensor {sensor}")
    field = args.field if getattr(args, "field", None) is not None else (None if _located(args) else 1.0)
    pop = pool.load_population(args.prior_from, sensor, getattr(args, "model", None), field)
    if getattr(args, "model", None) is None:
        args.model = pop["model"]
    if sensor is None:
        args.sensor = pop["sensor"]
    return pool.prior_of(pop)


def _located(args) -> bool:
    return any(getattr(args, k, None) is not None for k in ("lat", "location"))


def _ess(value) -> float | None:
    if value is None:
        return ESS_DEFAULT
    if not (value == 0 or value >= 20):
        raise InputError(f"--ess {value:g}: give 0 (run every step) or at least 20 effective samples",
                         hint="--ess 400 is the default")
    return float(value) if value else None
