"""`deepforge closed-loop`: the FE plant, IR camera, soft sensor and a controller in the loop.

At library level, for one scenario, a named suite or a production run (``--scenario
production-30``: nominal parts from preheated dies, the dies carried from part to part), judged
on the plant.

The MPC plans at a risk (``--risk``, default the settings' 0.1; ``none``: the spec's fixed
margin) with a run-to-run correction learned from measured parts: ``--correction FILE`` reads
and writes it (it persists across runs, as the MPC node's does), ``--commission N`` first
forges N parts over the suites' disturbances and measures each, and in a production run
``--measure-every N`` has the lab measure every N-th part, ``--lab-delay D`` parts later.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deepforge_ros.commands.options import add_lab_arguments, risk_option
from deepforge_ros.parallel import add_cluster_arguments
from deepforge_ros.spec import DEFAULT_SPEC_FILE

if TYPE_CHECKING:
    from deepforge_ros.control.closed_loop import Scenario


def scenario_from_options(oven_c: float, transport_s: float, forced_first_wait_s: float | None,
                          ir_noise_k: float) -> Scenario:
    """The scenario the options describe.

    It is the paper case (``PAPER_CASE``, its label) when they are its values, which are the
    defaults; else a "custom" one named by its values.
    """
    from deepforge_ros.control.closed_loop import PAPER_CASE, Scenario

    paper = (PAPER_CASE.oven_temperature_c, PAPER_CASE.transport_time_s,
             PAPER_CASE.forced_first_wait_s, PAPER_CASE.ir_noise_k)
    if (oven_c, transport_s, forced_first_wait_s, ir_noise_k) == paper:
        return PAPER_CASE
    forced = "none" if forced_first_wait_s is None else f"{forced_first_wait_s:g} s"
    return Scenario(f"custom: oven {oven_c:g} C, transport {transport_s:g} s, first wait "
                    f"{forced}, IR noise {ir_noise_k:g} K", oven_c, transport_s,
                    forced_first_wait_s, ir_noise_k)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``deepforge closed-loop`` to its parser."""
    from deepforge_ros.control.closed_loop import CONTROLLERS, PRODUCTION_RUNS, SUITES

    which = parser.add_mutually_exclusive_group()
    which.add_argument("--suite", choices=sorted(SUITES),
                       help="a named scenario suite (default: one scenario from the options)")
    which.add_argument("--scenario", choices=sorted(PRODUCTION_RUNS),
                       help="a production run: nominal parts one after the other from dies "
                       "preheated below their steady temperature, the dies carried from part "
                       "to part (each controller its own die history)")
    parser.add_argument("--press", nargs="+", metavar="NAME",
                        help="run the suite on these presses of the variant suite "
                             "(sim_plant.variation.VARIANTS; 'all' for every one), each judged "
                             "on its own plant, the oracle searching on it; with --scenario: "
                             "the one press the production run forges on")
    parser.add_argument("--risk", type=risk_option, default=0.1, metavar="ALPHA",
                        help="the MPC's chance constraint: P(largest grain size in field A > "
                        "limit) <= ALPHA (default 0.1); 0 or 'none': the spec's fixed margin")
    parser.add_argument("--commission", type=int, default=0, metavar="N",
                        help="commission the MPC on each press first: N parts over the suite's "
                        "disturbances (forced first waits of 5-40 s), each measured (default "
                        "0: the correction as it is)")
    add_lab_arguments(parser)
    parser.add_argument("--correction", metavar="JSON",
                        help="the MPC's correction state: read at the start (a missing file: "
                        "the prior), written at the end (one press only)")
    parser.add_argument("--cycles", type=_positive_int, metavar="N",
                        help="production run: the number of parts (default: the run's)")
    parser.add_argument("--controllers", nargs="+", choices=CONTROLLERS,
                        help="controllers to run (default: mpc; for a production run "
                        "open-loop and mpc)")
    parser.add_argument("--refine", type=_positive_int, default=None,
                        help="the plant's internal mesh subdivisions per output element "
                        "(default: the plant's)")
    parser.add_argument("--oven", type=float, default=1180.0, help="true oven temperature, C")
    parser.add_argument("--transport", type=float, default=10.0, help="transport time, s")
    parser.add_argument("--forced-first-wait", type=float, default=30.0,
                        help="a first wait the press is forced to (s); negative: none")
    parser.add_argument("--ir-noise", type=float, default=2.0, help="IR noise sigma, K")
    parser.add_argument("--optimizer", choices=("grid", "dual_annealing"), default="grid")
    parser.add_argument("--checkpoint", help="soft-sensor checkpoint (default: shipped model)")
    parser.add_argument("--spec", default=str(DEFAULT_SPEC_FILE), help="part specification")
    add_cluster_arguments(parser, default_workers=2)
    parser.add_argument("--oracle-workers", dest="workers", type=int,
                        help=argparse.SUPPRESS)  # the former name of --workers
    parser.add_argument("--output", help="write the full report as JSON to this file")
    parser.add_argument("--plot", metavar="PNG", help="planned / disturbed / corrected rows")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _started(predictor: Any) -> dict[str, Any]:
    """The code and model a run starts with (a long suite must not name a later commit)."""
    from deepforge_ros.provenance import provenance

    return provenance(
        model_id=predictor.model_id if predictor is not None else None,
        dataset_sha256=(predictor.checkpoint.dataset.get("sha256")
                        if predictor is not None else None),
        command="deepforge closed-loop " + " ".join(sys.argv[2:]))


def controllers_of(args: argparse.Namespace) -> list[str]:
    """The controllers to run: as given, else open-loop and mpc for a production run, else mpc."""
    if args.controllers:
        return list(args.controllers)
    return ["open-loop", "mpc"] if args.scenario else ["mpc"]


def run(args: argparse.Namespace) -> int:
    """Run the scenario or suite and print the report; exit 2 on a bad spec or cluster."""
    from deepforge_ros.control.closed_loop import ClosedLoop
    from deepforge_ros.control.mpc import MPCSettings
    from deepforge_ros.spec import SpecError, load_spec

    try:
        spec = load_spec(args.spec)
    except SpecError as error:
        print(f"deepforge closed-loop: {error}", file=sys.stderr)
        return 2
    if args.cycles is not None and not args.scenario:
        print("deepforge closed-loop: --cycles needs a production run (--scenario)",
              file=sys.stderr)
        return 2
    controllers = controllers_of(args)
    predictor = None
    if "mpc" in controllers:
        from deepforge_ros.model.inference import SoftSensor

        predictor = SoftSensor.load(args.checkpoint)
    plant = None
    if args.refine is not None:
        from sim_plant.process import Plant, PlantSettings

        plant = Plant(PlantSettings(refine=args.refine))
    settings = MPCSettings(spec=spec, optimizer=args.optimizer, risk=args.risk or None)
    if args.press and not args.scenario:
        return _run_presses(args, settings, controllers, predictor)
    press = None
    if args.press:
        from sim_plant.variation import VARIANTS

        if len(args.press) != 1 or args.press[0] not in VARIANTS:
            print(f"deepforge closed-loop: a production run takes one press of "
                  f"{', '.join(VARIANTS)}; got {' '.join(args.press)}", file=sys.stderr)
            return 2
        if plant is not None:
            print("deepforge closed-loop: --refine applies to the nominal plant only",
                  file=sys.stderr)
            return 2
        press = VARIANTS[args.press[0]]
    correction = _open_correction(args, press)
    loop = ClosedLoop(predictor, settings, plant, press=press, correction=correction)
    if args.commission and predictor is not None:
        _commission(args, loop)
    if args.scenario:
        code = _run_production(args, loop, controllers, predictor)
    else:
        code = _run_scenarios(args, loop, controllers, predictor, spec)
    if args.correction and loop.correction is not None:
        loop.correction.save(args.correction)
        print(f"correction saved to {args.correction}: {loop.correction.describe()}",
              file=sys.stderr)
    return code


def _open_correction(args: argparse.Namespace, press: Any) -> Any:
    """The correction the MPC starts from: ``--correction``'s file, else the prior."""
    from deepforge_ros.control.closed_loop import press_name
    from deepforge_ros.control.correction import GrainCorrection

    name = press_name(press)
    if not args.correction:
        return GrainCorrection(name)
    correction, note = GrainCorrection.open(args.correction, name)
    if note:
        print(f"deepforge closed-loop: {note}", file=sys.stderr)
    return correction


def _commission(args: argparse.Namespace, loop: Any) -> None:
    """Commission the loop's MPC on ``--commission`` measured parts; progress on stderr."""
    from deepforge_ros.control.closed_loop import commission, commissioning_parts

    for row in commission(loop, commissioning_parts(args.commission)):
        update = row["update"]
        text = (f"residual {update['residual_um']:+.1f} um -> bias {update['bias_um']:+.2f} "
                f"um" if isinstance(update, dict) else update)
        print(f"  commissioning {row['part']}: waits "
              f"{'/'.join(f'{w:g}' for w in row['waits_s'])} s, true max grain in A "
              f"{row['max_grain_a_um']:.1f} um, {text}", file=sys.stderr, flush=True)


def _run_scenarios(args: argparse.Namespace, loop: Any, controllers: list[str],
                   predictor: Any, spec: Any) -> int:
    """One scenario or a named suite; the report on stdout (and --output, --plot)."""
    from deepforge_ros.control.closed_loop import SUITES, run_suite, save_report
    from deepforge_ros.parallel import ClusterError, cluster

    if args.suite:
        scenarios = SUITES[args.suite]()
    else:
        forced = None if args.forced_first_wait < 0 else args.forced_first_wait
        scenarios = [scenario_from_options(args.oven, args.transport, forced, args.ir_noise)]

    started = _started(predictor)
    try:
        with cluster(args.workers, args.scheduler) as client:
            report = run_suite(loop, scenarios, controllers, client=client,
                               progress=not args.json)
    except ClusterError as error:
        print(f"deepforge closed-loop: {error}", file=sys.stderr)
        return 2
    report["risk"] = loop.settings.risk
    if loop.correction is not None:
        from deepforge_ros.control.closed_loop import correction_view

        report["correction"] = {**(correction_view(loop.correction, loop.settings.risk) or {}),
                                "describe": loop.correction.describe()}
    if args.output:
        report["provenance"] = started
        save_report(report, args.output)
    if args.plot:
        from deepforge_ros.control.figures import plot_corrections

        plot_corrections(Path(args.plot), report, spec)
    if args.json:
        clean: dict[str, Any] = {k: v for k, v in report.items() if not k.startswith("_")}
        print(json.dumps(clean, indent=1, default=str))
        return 0
    for controller, block in report["controllers"].items():
        print(f"{controller}: spec met in {block['spec_met']}/{report['scenarios']} "
              f"scenarios, mean total wait {block['mean_total_wait_s']:.1f} s")
        for r in block["results"]:
            waits = "/".join(f"{w:g}" for w in r["waits_s"])
            ms = ", ".join(f"{t:.0f}" for t in r["decision_ms"])
            print(f"  {r['scenario']['name']:<40} waits {waits:<12} max grain in A "
                  f"{r['max_grain_a_um']:5.1f} um ({'met' if r['spec_met'] else 'VIOLATED'},"
                  f" {r['violating_nodes']} nodes)  decisions {ms} ms")
    if "mpc_met_rate_where_oracle_can" in report:
        print(f"mpc meets the spec in {report['mpc_met_where_oracle_can']} of "
              f"{report['oracle_feasible']} scenarios where the oracle can; mean total wait "
              f"{report.get('mpc_vs_oracle_mean_total_wait', float('nan')):.3f} x the oracle's")
    return 0


def _run_presses(args: argparse.Namespace, settings: Any, controllers: list[str],
                 predictor: Any) -> int:
    """The suite (default press-6) on each named press, totals inside / outside the ranges."""
    from deepforge_ros.control.closed_loop import SUITES, run_press_suite, save_report
    from deepforge_ros.parallel import ClusterError, cluster
    from sim_plant.variation import VARIANTS

    names = list(VARIANTS) if args.press == ["all"] else list(args.press)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        print(f"deepforge closed-loop: unknown press(es) {', '.join(unknown)}; known: "
              f"{', '.join(VARIANTS)}", file=sys.stderr)
        return 2
    scenarios = SUITES[args.suite or "press-6"]()
    started = _started(predictor)

    partial: dict[str, Any] = {"presses": {}}

    def keep(name: str, block: dict[str, Any]) -> None:
        partial["presses"][name] = block
        met = ", ".join(f"{c} {b['spec_met']}/{len(scenarios)}"
                        for c, b in block["controllers"].items())
        print(f"  {name}: {met}", file=sys.stderr, flush=True)
        if args.output:  # a long suite keeps what it has
            save_report({"partial": True, "provenance": started, **partial}, args.output)

    try:
        with cluster(args.workers, args.scheduler) as client:
            report = run_press_suite(predictor, settings,
                                     {n: VARIANTS[n] for n in names}, scenarios, controllers,
                                     client=client, on_press=keep,
                                     commission_parts=args.commission)
    except ClusterError as error:
        print(f"deepforge closed-loop: {error}", file=sys.stderr)
        return 2
    report["provenance"] = started
    if args.output:
        save_report(report, args.output)
    if args.json:
        print(json.dumps(report, indent=1, default=str))
    else:
        print(format_presses(report))
    return 0


def format_presses(report: dict[str, Any]) -> str:
    """The press suite as text: one line per press, then the totals."""
    lines = [f"{'press':<30} {'in/out':<7} " + " ".join(f"{c:>10}" for c in
                                                     report["controllers"])
             + "  bound covers  alarms"]
    for name, block in report["presses"].items():
        from deepforge_ros.control.closed_loop import press_totals

        totals = press_totals([block])
        sensor = totals["sensor"]
        lines.append(
            f"{name:<30} {'out' if block['outside_training'] else 'in':<7} "
            + " ".join(f"{block['controllers'][c]['spec_met']:>7}/{block['scenarios']:<2}"
                       for c in report["controllers"])
            + f"  {sensor['bound_covers_true_grain_a']:>12.2f}  {sensor['alarm_rate']:>6.2f}")
    for part, t in report["totals"].items():
        if not t["presses"]:
            continue
        ctl = ", ".join(f"{c} {v['spec_met']}/{v['runs']}" for c, v in t["controllers"].items())
        line = f"{part} ({t['presses']} presses): {ctl}"
        if "oracle_feasible" in t:
            line += (f"; mpc met {t['mpc_met_where_oracle_can']} of {t['oracle_feasible']} "
                     f"where the oracle can, mean wait {t['mpc_vs_oracle_mean_total_wait']:.2f}"
                     "x the oracle's")
        s = t["sensor"]
        line += (f"; bound (level {s['bound_level']}) covers the true grain A in "
                 f"{s['bound_covers_true_grain_a']:.2f} of {s['runs']} runs, alarm in "
                 f"{s['alarm_rate']:.2f}")
        lines.append(line)
    return "\n".join(lines)


def _run_production(args: argparse.Namespace, loop: Any, controllers: list[str],
                    predictor: Any) -> int:
    """A production run in this process (the parts depend on each other: no cluster)."""
    from deepforge_ros.control.closed_loop import (
        PRODUCTION_RUNS,
        format_production,
        run_production,
        save_report,
    )

    started = _started(predictor)
    production = PRODUCTION_RUNS[args.scenario]

    def progress(controller: str, part: Any) -> None:
        if not args.json:
            r = part.result
            print(f"  {controller} part {part.index + 1}: thermocouple "
                  f"{part.thermocouple_at_oven_exit_c:.1f} C, waits "
                  f"{'/'.join(f'{w:g}' for w in r.waits_s)} s, max grain in A "
                  f"{r.max_grain_a_um:.1f} um", file=sys.stderr, flush=True)

    report = run_production(loop, production, controllers, parts=args.cycles,
                            on_part=progress, measure_every=args.measure_every,
                            lab_delay_parts=args.lab_delay)
    if args.output:
        report["provenance"] = started
        save_report(report, args.output)
    if args.plot:
        from deepforge_ros.control.figures import plot_production

        plot_production(Path(args.plot), report, loop.spec)
    if args.json:
        clean: dict[str, Any] = {k: v for k, v in report.items() if not k.startswith("_")}
        print(json.dumps(clean, indent=1, default=str))
    else:
        print(format_production(report))
    return 0
