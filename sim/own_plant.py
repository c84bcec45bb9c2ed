"""``python -m sim scenario``: a calibrated scenario file for a user's own plant.

Either a random plant of the user's sizes (L, N, M; K = N unless ``--K``), drawn as the
shipped ones are (:func:`wncs.scenario.generate`), or the user's own A, B, C, W, V
(and optionally Q, R) from an ``.npz`` or a JSON file (:func:`wncs.scenario.from_plant`).
The channels get the calibrated chains of SPEC §2 (``BAD_BIAS``, ``STAY_LO``/``STAY_HI``
of :mod:`sim.calibrate`) unless told otherwise. The file is written, read back with
:func:`wncs.scenario.load`, and its actuator loss rates go into the service's loss-rates
file (``models/loss_rates.json``), so that the loss-aware policies run at once.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
from pathlib import Path

import numpy as np

from wncs.lqr import dlqr
from wncs.scenario import (
    METHODS,
    PLANT_FIELDS,
    PLANT_REQUIRED,
    Scenario,
    ScenarioError,
    from_dict,
    from_plant,
    generate,
    load,
    save,
)

from .paths import LOSS_RATES, ROOT, SCENARIOS

# a scenario name is also a file name and a key of the service (its plant-id rule)
NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}$")


class UsageError(ValueError):
    """A command line that cannot be carried out (one line, exit status 2)."""


def read_plant(path) -> dict[str, np.ndarray]:
    """The matrices of a plant file: ``.npz`` (arrays named A, B, C, W, V, optionally Q,
    R) or JSON (one object with those keys, matrices as lists of rows)."""
    path = Path(path)
    if not path.is_file():
        raise ScenarioError("<plant>", f"cannot read {path}: no such file")
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except ValueError as e:  # object arrays, a file that is not an npz
            raise ScenarioError("<plant>", f"{path} is not a numeric .npz file ({e})") from None
        except OSError as e:
            raise ScenarioError("<plant>", f"cannot read {path}: {e}") from None
    elif path.suffix == ".json":
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ScenarioError("<plant>", f"{path} is not valid JSON ({e.msg}, line "
                                           f"{e.lineno})") from None
        if not isinstance(data, dict):
            raise ScenarioError("<plant>", f"{path} must hold one JSON object with keys "
                                           f"{', '.join(PLANT_FIELDS)}")
    else:
        raise ScenarioError("<plant>", f"{path}: a plant file is an .npz or a .json")
    unknown = sorted(set(data) - set(PLANT_FIELDS))
    if unknown:
        raise ScenarioError(unknown[0], f"is not a plant matrix (a plant file has "
                                        f"{', '.join(PLANT_REQUIRED)} and optionally Q, R)")
    for key in PLANT_REQUIRED:
        if key not in data:
            raise ScenarioError(key, f"is missing from {path.name} (a plant file needs "
                                     f"{', '.join(PLANT_REQUIRED)}; Q and R default to I)")
    return data


def build(args) -> Scenario:
    """The scenario the command line describes, validated as a scenario file is."""
    from .calibrate import BAD_BIAS, STAY_HI, STAY_LO  # sim.env's imports only when run

    for key, calibrated in (("bad_bias", BAD_BIAS), ("stay_lo", STAY_LO), ("stay_hi", STAY_HI)):
        if getattr(args, key) is None:
            setattr(args, key, calibrated)
    if not (np.isfinite(args.bad_bias) and args.bad_bias > 0):
        raise UsageError(f"--bad-bias must be > 0 (1 = unbiased), got {args.bad_bias}")
    if not 0.0 <= args.stay_lo <= args.stay_hi < 1.0:
        raise UsageError(f"need 0 <= --stay-lo <= --stay-hi < 1 (a chain that always stays "
                         f"is not ergodic), got {args.stay_lo}, {args.stay_hi}")
    chains = {"bad_bias": args.bad_bias, "stay_lo": args.stay_lo, "stay_hi": args.stay_hi}
    if args.plant is not None:
        if args.method is not None:
            raise UsageError("--method draws a random plant; it does not apply to --plant")
        plant = read_plant(args.plant)
        name = args.name or Path(args.plant).stem
        _check_name(name)
        sc = from_plant(plant["A"], plant["B"], plant["C"], plant["W"], plant["V"],
                        Q=plant.get("Q"), R=plant.get("R"), L=args.L, seed=args.seed,
                        name=name, **chains)
        for flag, have in (("N", sc.N), ("M", sc.M), ("K", sc.K)):
            want = getattr(args, flag)
            if want is not None and want != have:
                raise UsageError(f"--{flag} {want} disagrees with the plant file ({flag} = "
                                 f"{have}); leave it out")
    else:
        if args.N is None or args.M is None:
            raise UsageError("give --L, --N and --M (and optionally --K), or --plant FILE")
        K = args.K or args.N
        if args.L > args.M + args.N:
            raise UsageError(f"--L {args.L} channels exceed the M+N = {args.M + args.N} "
                             "devices")
        name = args.name or (f"L{args.L}-N{args.N}-M{args.M}"
                             + (f"-K{K}" if K != args.N else "") + f"-seed{args.seed}")
        _check_name(name)
        try:
            sc = generate(K, args.M, args.N, args.L, seed=args.seed, name=name,
                          method=args.method, **chains)
        except ValueError as e:  # no draw within the bound
            raise UsageError(str(e)) from None
    sc = dataclasses.replace(sc, slot_ms=args.slot_ms, p_max_dbm=args.p_max_dbm,
                             noise_dbm=args.noise_dbm, rate=args.rate,
                             blocklength=args.blocklength)
    sc = from_dict(sc.to_dict())  # every field checked as a scenario file's would be
    try:
        F, _ = dlqr(sc.A, sc.B, sc.Q, sc.R, sc.beta)
        ok = bool(np.all(np.isfinite(F)))
    except (np.linalg.LinAlgError, ValueError):
        ok = False
    if not ok:
        raise ScenarioError("Q", "the LQR design (discounted Riccati equation) has no "
                                 "solution for this A, B, Q, R: make Q positive definite, or "
                                 "let Q see every unstable mode")
    return sc


def _check_name(name: str) -> None:
    if not NAME.match(name):
        raise ScenarioError("name", f"{name!r} is not a scenario name (letters, digits and "
                                    "-_. only, not starting with . or -, at most 128)")


def _check_shipped(sc: Scenario, out: Path, loss_rates: Path | None) -> None:
    """Refuse to replace a shipped scenario (its file or its loss-rates entry) by another."""
    shipped = SCENARIOS / f"{sc.name}.json"
    if not shipped.is_file():
        return
    try:
        same = load(shipped).content_hash() == sc.content_hash()
    except ScenarioError:
        same = False
    if same:
        return
    if loss_rates is not None:
        raise UsageError(f"'{sc.name}' is the name of a shipped scenario: its entry in the "
                         f"loss-rates file would be replaced; choose another --name")
    if out.resolve() == shipped.resolve():
        raise UsageError(f"{out} is a shipped scenario file; choose another --out")


def cmd_scenario(args) -> int:
    try:
        sc = build(args)
        out = Path(args.out) if args.out else Path(f"{sc.name}.json")
        rates_path = None if args.no_loss_rates else Path(args.loss_rates)
        _check_shipped(sc, out, rates_path)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out.parent.mkdir(parents=True, exist_ok=True)
    save(sc, out)
    back = load(out)
    if back.content_hash() != sc.content_hash():  # save/load are exact: never expected
        print(f"error: {out} does not read back as written", file=sys.stderr)
        return 1
    ev = np.linalg.eigvals(back.A)
    print(f"wrote {out}: scenario '{back.name}', K {back.K}, M {back.M}, N {back.N}, "
          f"L {back.L}, seed {back.seed}, hash {back.content_hash()[:12]}")
    print(f"  plant: {back.recipe.get('plant') or back.recipe['A']}; eigenvalues of A: "
          f"|λ| in [{np.abs(ev).min():.4g}, {np.abs(ev).max():.4g}]")
    print(f"  channels: bad_bias {back.recipe['bad_bias']}, stay in "
          f"[{back.recipe['stay_lo']}, {back.recipe['stay_hi']}], P_max {back.p_max_dbm} dBm, "
          f"noise {back.noise_dbm} dBm, b/l {back.rate}, l {back.blocklength}, slot "
          f"{back.slot_ms} ms")
    if rates_path is None:
        print("  loss rates: not written (--no-loss-rates)")
        return 0
    from .calibrate import write_loss_rates

    # a large unstable plant may overflow (warnings only) in the simulated runs of the
    # entry (the fallback's J); the rates themselves count deliveries only
    with np.errstate(all="ignore"):
        entry = write_loss_rates([back], rates_path)[back.name]
    print(f"  loss rates: entry '{back.name}' in {_shown(rates_path)} (seed {entry['seed']}, "
          f"{entry['episodes']} episodes × 100 slots), actuator loss rate E_n:")
    for sched, E in entry["rates"].items():
        E = np.asarray(E)
        print(f"    {sched:<12} mean {E.mean():.3f}  min {E.min():.3f}  max {E.max():.3f}")
    fb = entry.get("fallback")
    if isinstance(fb, dict) and fb.get("J"):
        js = ", ".join(f"{k} {v:.4g}" for k, v in sorted(fb["J"].items(), key=lambda kv: kv[1]))
        print(f"  fallback: {fb['policy']} (J over {fb['episodes']} episodes, seed "
              f"{fb['seed']}: {js})")
    return 0


def _shown(path: Path) -> str:
    """A path as the user knows it: relative to the checkout when it lies inside."""
    try:
        return str(path.resolve().relative_to(ROOT.resolve()))
    except ValueError:
        return str(path)


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def add_parser(sub) -> None:
    """Register ``scenario`` on the subcommands of ``python -m sim``."""
    sp = sub.add_parser("scenario", help="write a calibrated scenario file for your own plant",
                        description="Write a calibrated scenario file for a random plant of "
                        "your sizes or for your own A, B, C, W, V, and its loss rates.")
    sp.add_argument("--L", type=_positive, required=True, help="channels")
    sp.add_argument("--N", type=_positive, help="actuators (random plant)")
    sp.add_argument("--M", type=_positive, help="sensors (random plant)")
    sp.add_argument("--K", type=_positive, help="state dimension (random plant; default N)")
    sp.add_argument("--plant", default=None, metavar="FILE",
                    help="your A, B, C, W, V (optionally Q, R) as an .npz or a JSON object")
    sp.add_argument("--name", default=None, help="scenario name (default: the plant file's "
                    "stem, or L{L}-N{N}-M{M}-seed{seed})")
    sp.add_argument("--seed", type=int, default=0, help="seed of the plant and channel draws")
    sp.add_argument("--out", default=None, help="scenario file to write (default NAME.json)")
    sp.add_argument("--slot-ms", type=float, default=10.0)
    sp.add_argument("--method", choices=METHODS, default=None,
                    help="how a random plant's T is drawn (default: rejection up to K = 20, "
                    "as the shipped files, orthogonal beyond)")
    sp.add_argument("--bad-bias", type=float, default=None,
                    help="down/up bias of the channel chains (default: the SPEC §2 "
                    "calibration, sim.calibrate.BAD_BIAS)")
    sp.add_argument("--stay-lo", type=float, default=None,
                    help="lowest stay probability (default: calibrated STAY_LO)")
    sp.add_argument("--stay-hi", type=float, default=None,
                    help="highest stay probability (default: calibrated STAY_HI)")
    sp.add_argument("--p-max-dbm", type=float, default=23.0)
    sp.add_argument("--noise-dbm", type=float, default=-60.0)
    sp.add_argument("--rate", type=float, default=2.0, help="b/l, bits per symbol")
    sp.add_argument("--blocklength", type=_positive, default=200)
    sp.add_argument("--loss-rates", default=str(LOSS_RATES), metavar="PATH",
                    help="the service's loss-rates file to add the entry to "
                    "(default models/loss_rates.json)")
    sp.add_argument("--no-loss-rates", action="store_true",
                    help="do not estimate or write loss rates")
    sp.set_defaults(fn=cmd_scenario)
