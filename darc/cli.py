"""``darc`` command line: one entry point, one real subparser per job.

    darc up --scenario A --method PO-HU --steps 500       the services as processes over Zenoh, one episode
    darc simulator|planner|sampler|predictor|bridge|viz   one service (--config FILE, flags override it)
    darc run --scenario A --method PO-HU --steps 500      one closed-loop episode (in process)
    darc bench planner --json                             candidate-evaluation timings
    darc model info                                       f(theta) of the paper's 'Given' pose

Every subcommand's flags come from the module that runs it (``add_args``); only the chosen
subcommand's module is imported, so ``darc --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys

from services.runtime.affinity import one_blas_thread

one_blas_thread(os.environ)  # before numpy loads BLAS: every command (`darc run` too) computes as the services do
import numpy as np  # noqa: E402

from services.domain.errors import DarcValueError

PAPER_GIVEN = {"x": 0.987, "y": 0.201, "z": 1.105, "roll": 1.266, "pitch": -0.046, "yaw": -0.093}

SERVICES = {
    "simulator": ("services.simulator.service", "the simulator service: scenario, human model, plant; closes the loop"),
    "planner": ("services.planner.service", "the planner service: Algorithm 1 over Zenoh, and the plan queryable"),
    "sampler": ("services.sampler.service", "the sampler service: CVAE candidate sets on a queryable"),
    "predictor": ("services.predictor.service", "the predictor service: forecasts of the human's next poses"),
    "bridge": ("services.bridge.service", "the ROS 2 bridge (rmw_zenoh) in the simulator's place: a real robot"),
    "viz": ("services.viz.service", "the Rerun viewer service: records or streams an episode"),
}
"""``darc <service>``: module with ``add_args(parser)`` and ``run(args, parser)``."""

TOOLS = {
    "router": ("services.runtime.router", "a Zenoh router for multi-host deployments"),
    "certs": ("services.runtime.certs", "test CA + per-identity certificates for the secure profile (deploy/secure/)"),
    "worker": ("experiments.worker", "Dask workers for darc experiment table3 --scheduler (dask worker alias)"),
    "screenshot": ("services.viz.screenshot", "a PNG of a recording's default Rerun view at one step (headless Chromium)"),
}
"""``darc <tool>``: module with ``add_args(parser)`` and ``run(args)``."""

NESTED = {
    "train": ("retrain a shipped model (commands in models/*/card.json)",
              {"cvae": ("services.sampler.train", "train the CVAE sampler (Section 5.1)"),
               "lstm": ("services.predictor.train", "train the forecasting LSTM")}),
    "dataset": ("training data sets (docs/DECISIONS.md section 7)",
                {"cvae": ("services.sampler.dataset", "CVAE training triples (theta0, theta, s) to an .npz")}),
    "experiment": ("regenerate the paper's evaluations",
                   {"table3": ("experiments.table3", "Tables 3-5, Figures 5-6 (paired trials, claims)"),
                    "cvae": ("experiments.cvae_report", "Tables 1-2, Figure 4 (experiments/cvae/)"),
                    "predictor": ("darc.cli", "LSTM accuracy vs baselines, and the drift comparison"),
                    "physics": ("experiments.physics", "Tables 3-4 on the physics plant beside the kinematic one")}),
}
"""``darc <group> <target>``: module with ``add_args`` and ``run``."""


class Parser(argparse.ArgumentParser):
    """One line for a usage error: what was wrong, and where the help is."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


# ---------------------------------------------------------------------------- in-process commands
def add_run_args(r: argparse.ArgumentParser) -> None:
    from services.planner.core import METHODS, VARIANTS
    from services.predictor.forecast import BACKENDS
    from services.sampler.generators import GENERATORS

    r.add_argument("--scenario", choices=("A", "B"), default="A", help="trajectory (default A)")
    r.add_argument("--method", choices=tuple(METHODS), default="PO-HU", help="Table 3 method (default PO-HU)")
    r.add_argument("--variant", choices=tuple(VARIANTS), default="darc",
                   help="darc (default: pose changes priced and spread, joint limits seen) or paper "
                        "(Algorithm 1 as printed, the paper-reproduction tables)")
    r.add_argument("--steps", type=int, default=500, help="control steps T (default 500)")
    r.add_argument("--seed", type=int, default=0, help="episode seed (default 0)")
    r.add_argument("--eta", type=float, default=0.3, help="disturbance strength (default 0.3)")
    r.add_argument("--horizon", "-H", type=int, default=8, help="planning horizon H (default 8)")
    r.add_argument("--q", type=float, default=1500.0, help="Q = q I6 (default 1500)")
    r.add_argument("--solver", choices=("closed_form", "qp"), default=None,
                   help="control law: closed_form (eq. (9)) or qp (velocity and joint limits); default: the variant's")
    r.add_argument("--evaluator", choices=("compiled", "numpy"), default="compiled", help="Riccati evaluator")
    r.add_argument("--predictor", choices=BACKENDS, default="nominal",
                   help="reference source: nominal (N experiments) or lstm (P experiments)")
    r.add_argument("--drift", choices=("add", "mean"), default=None,
                   help="drift of the reference: add (the paper's: D alpha per step) or mean (the forecast is the mean path); "
                        "docs/DECISIONS.md section 6; default: 'mean' with the LSTM (measured better), 'add' otherwise")
    r.add_argument("--generator", choices=GENERATORS, default="cvae", help="candidates of the PO methods")
    r.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def cmd_run(args: argparse.Namespace) -> int:
    import time

    from services.domain.summary import summary_lines
    from services.inprocess import EpisodeConfig, episode_summary, run_episode
    from services.planner.core import PlannerConfig, default_drift

    pc = PlannerConfig(method=args.method, variant=args.variant, H=args.horizon, q_weight=args.q, eta=args.eta,
                       solver=args.solver, evaluator=args.evaluator,
                       drift=args.drift or default_drift(args.predictor), generator=args.generator)
    cfg = EpisodeConfig(scenario=args.scenario, steps=args.steps, seed=args.seed, planner=pc, predictor=args.predictor)
    t0 = time.monotonic()
    res = run_episode(cfg)
    out = episode_summary(cfg, res, time.monotonic() - t0)  # the keys of darc up --json (services/domain/summary.py)
    print(json.dumps(out) if args.json else "\n".join(summary_lines(out)))
    return 0


def add_args(p: argparse.ArgumentParser) -> None:
    """``darc experiment predictor``'s flags (this module runs it)."""
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")
    p.add_argument("--seeds", type=int, default=10, help="seeds of realised A/B paths (default 10)")
    p.add_argument("--loop-seeds", type=int, default=5, help="closed-loop seeds for the drift comparison (default 5)")
    p.add_argument("--steps", type=int, default=500, help="episode length of the drift comparison (default 500)")
    p.add_argument("--no-loop", action="store_true", help="skip the closed-loop drift comparison")


def run(args: argparse.Namespace) -> int:
    """``darc experiment predictor``: LSTM accuracy vs baselines, and DESIGN decision 6."""
    from experiments import predictor_drift as drift, predictor_eval as evaluate

    res = evaluate.experiment_predictor(seeds=tuple(range(args.seeds)))
    if not args.no_loop:
        res["drift_closed_loop"] = drift.compare_drift(seeds=range(args.loop_seeds), steps=args.steps)
    if args.json:
        res.pop("markdown", None)
        print(json.dumps(res, default=float))
        return 0
    print(evaluate.render_markdown(res))
    if "drift_closed_loop" in res:
        print()
        print(drift.render_markdown(res["drift_closed_loop"]))
    return 0


def add_model_args(m: argparse.ArgumentParser) -> None:
    m.add_argument("what", choices=("info",), help="info: f(theta) of the paper's 'Given' pose beside the paper's")
    m.add_argument("--torso", type=float, default=0.0, help="torso height (m; default 0)")
    m.add_argument("--json", action="store_true", help="print as one JSON object")


def cmd_model(args: argparse.Namespace) -> int:
    from services.domain.robot import FetchModel
    from services.domain.scenario import THETA_GIVEN

    from experiments.paper_data import PAPER_TABLE1

    model = FetchModel(torso=args.torso)
    s = model.fk(np.array(THETA_GIVEN))
    ours = dict(zip(PAPER_GIVEN, (float(v) for v in s)))
    rows = np.array([r[:14] for r in PAPER_TABLE1[1:]], dtype=float)  # Table 1 samples 1-20: theta, printed s
    samples_err = float(np.abs(model.fk(rows[:, :8]) - rows[:, 8:]).max())
    if args.json:
        print(json.dumps({"theta": THETA_GIVEN, "torso": args.torso, "ours": ours, "paper": PAPER_GIVEN,
                          "table1_samples_max_abs_error": samples_err}))
        return 0
    print(f"f(theta) for the paper's Table 1 'Given' theta = {list(THETA_GIVEN)}, torso {args.torso} m")
    print(f"{'':>6} {'ours':>9} {'paper':>9}")
    for k in PAPER_GIVEN:
        print(f"{k:>6} {ours[k]:>9.4f} {PAPER_GIVEN[k]:>9.3f}")
    print(f"Table 1 samples 1-20: max |f(theta) - printed s| = {samples_err:.4f} (printing precision ~0.001), so the "
          f"z and roll gaps of the 'Given' row are the paper's: that row is inconsistent with its own samples "
          f"(docs/DECISIONS.md, 'Roll of the Given pose')")
    return 0


# ---------------------------------------------------------------------------- tools over Zenoh
def add_client_args(q: argparse.ArgumentParser, timeout: float) -> None:
    q.add_argument("--robot", default="fetch", help="robot key prefix (default fetch)")
    q.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to connect to (default: $DARC_CONNECT, comma-separated, e.g. the router's "
                        "tcp/HOST:7447; unset, every service of the embedded mesh on loopback)")
    q.add_argument("--timeout", type=float, default=timeout, help=f"seconds to wait for replies (default {timeout:g})")
    q.add_argument("--secure", default=None, metavar="CERTS_DIR",
                   help="secure profile (client identity; default $DARC_SECURE)")


def add_plan_args(q: argparse.ArgumentParser) -> None:
    q.description = ("Ask the running planner for a plan: a plan_request (proto/README.md) as JSON in, the "
                     "plan_reply as JSON out. The request needs a reference window (H + 1 poses) unless a "
                     "predictor runs: --scenario builds one from a scenario's nominal path. Example: darc plan "
                     "--scenario A --step 0 --json '{\"theta0\": [0, 0.2, -0.18, -0.5, -0.68, -0.24, 0.95, 2.1], "
                     "\"base\": [0, 0, 0]}'")
    q.add_argument("--json", metavar="REQUEST",
                   help="plan_request as a JSON object, e.g. '{\"theta0\": [8 numbers], \"base\": [0, 0, 0]}'; "
                        "optional with --scenario (then theta0 is the paper's 'Given' configuration, base at 0)")
    q.add_argument("--scenario", choices=("A", "B"),
                   help="add the reference window r~(k..k+H) of this scenario's nominal path (and H)")
    q.add_argument("--step", type=int, default=0, help="step k of the scenario's window (default 0)")
    q.add_argument("--horizon", "-H", type=int, default=None,
                   help="H of the built window (default: the request's H, else 8)")
    add_client_args(q, 3.0)


def plan_request_of(args: argparse.Namespace):
    """The request ``darc plan`` sends: the --json object (text as typed without --scenario),
    with --scenario's reference window and H added when the request has none, and ``drift``
    'add' with it (a nominal path holds none of the human's mean drift; a planner configured for
    forecasts, drift 'mean', would otherwise take the window for one)."""
    from services.client import PlanError, scenario_reference
    from services.domain.scenario import THETA_GIVEN

    if args.json is None and args.scenario is None:
        raise PlanError("expected --json REQUEST (a plan_request) or --scenario A/B but found neither "
                        "(see 'darc plan --help')")
    if args.scenario is None:
        return args.json
    try:
        req = json.loads(args.json) if args.json is not None else {}
    except json.JSONDecodeError as exc:
        raise PlanError(f"--json: expected a JSON object but found invalid JSON ({exc.msg} at line {exc.lineno}, "
                        f"column {exc.colno})") from None
    if not isinstance(req, dict):
        raise PlanError(f"--json: expected a JSON object (a plan_request) but found {type(req).__name__}")
    req.setdefault("theta0", list(THETA_GIVEN))
    req.setdefault("base", [0.0, 0.0, float(req["theta0"][0]) if isinstance(req["theta0"], list) and req["theta0"] else 0.0])
    if "reference" not in req:
        H = args.horizon if args.horizon is not None else req.get("H", 8)
        req["H"] = H
        req["reference"] = scenario_reference(args.scenario, args.step, H).tolist()
        req.setdefault("drift", "add")
    return req


def cmd_plan(args: argparse.Namespace) -> int:
    from services.client import PlanError, PlannerClient

    try:
        request = plan_request_of(args)
        with PlannerClient(robot=args.robot, connect=args.connect, timeout=args.timeout, secure=args.secure) as c:
            reply = c.plan_json(request)
    except PlanError as exc:
        print(f"darc plan: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(reply))
    if reply.get("kind") == "error":
        print(f"darc plan: the planner refused the request ({reply.get('reason', '?')}): {reply.get('error')}",
              file=sys.stderr)
    elif reply.get("degraded"):
        print(f"darc plan: degraded plan: {reply.get('note', '')}", file=sys.stderr)
    return 0 if reply.get("kind") == "plan_reply" else 1


def add_health_args(h: argparse.ArgumentParser) -> None:
    h.add_argument("services", nargs="*", help="services to ask (default: every one that answers darc/<robot>/*/health)")
    add_client_args(h, 2.0)


def cmd_health(args: argparse.Namespace) -> int:
    from services.client import PlanError, PlannerClient

    out = {}
    with PlannerClient(robot=args.robot, connect=args.connect, timeout=args.timeout, secure=args.secure) as c:
        for name in args.services:
            try:
                out[name] = c.health(name)
            except (PlanError, ValueError) as exc:
                out[name] = {"error": str(exc)}
        if not args.services:  # one wildcard query; a service alive but silent is named
            out = c.health_all()
            for name in c.alive():
                out.setdefault(name, {"error": f"{name}: alive, but no health reply within {args.timeout} s"})
        where = ", ".join(c.endpoints)
    print(json.dumps(out))
    if not out:
        print(f"darc health: no service answered (robot {args.robot!r}; looked at {where}); "
              "start them (darc up) or point --connect at them", file=sys.stderr)
        return 1
    return 0 if all("error" not in v for v in out.values()) else 1


# ---------------------------------------------------------------------------- benchmarks
def _bench_loop(args) -> int:
    from services.launcher import bench_loop

    res = bench_loop(rate=args.rate, seconds=args.seconds, method=args.method, base_port=args.base_port,
                     generator=args.generator, backend=args.backend, speculate=not args.no_speculate, plant=args.plant,
                     load=args.load, config=args.config, rt_priority=args.rt_priority, nice=args.nice, cpus=args.cpus,
                     switch_interval=args.switch_interval, cpu_latency_us=args.cpu_latency_us,
                     stalls=not args.no_stall_monitor)
    st = res.get("stalls")
    stalls = "" if not st else (f"; machine stalls (monitor at {st['policy']}): {st['late_half_period']} >= half a "
                                f"period, {st['late_period']} >= a period, longest {st['max_ms']:.1f} ms; "
                                f"{st['missed_with_stall_half_period']} of the {st['missed_listed']} missed steps listed "
                                f"had one >= half a period in their window")
    print(json.dumps(res) if args.json else
          f"{res['rate_hz']:g} Hz, {res['steps']} steps, load {res['load']}: missed {res['missed']}, state->command "
          f"p50 {res['p50_ms']:.2f} ms, p99 {res['p99_ms']:.2f} ms (load average {res['loadavg_1min']}){stalls}")
    return 0 if res.get("ok", True) else 1


def _bench_plan_load(args) -> int:
    from services.bench.plan_load import bench_plan_load

    res = bench_plan_load(clients=args.clients, rate=args.rate, seconds=args.seconds, base_port=args.base_port,
                          workers=args.workers, pool=args.pool)
    print(json.dumps(res) if args.json else json.dumps(res, indent=1))
    return 0 if res["mismatched"] == 0 and res["lost"] == 0 and res["errors"] == 0 else 1


def _bench_planner(args) -> int:
    from services.bench.planner import bench_planner

    res = bench_planner(repeats=args.repeats, evaluator=args.evaluator)
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"evaluator {res['evaluator']}, {res['repeats']} repeats, one core: {res['pinned_one_core']}")
    print(f"{'N':>5} {'H':>4} {'p50 ms':>9} {'p99 ms':>9}")
    for r in res["results"]:
        print(f"{r['candidates']:>5} {r['horizon']:>4} {r['p50_ms']:>9.4f} {r['p99_ms']:>9.4f}")
    return 0


def _bench_sampler(args) -> int:
    from services.sampler.bench import bench_sampler

    res = bench_sampler(repeats=args.repeats)
    print(json.dumps(res) if args.json else "\n".join(
        f"samples {r['samples']:>4} refine {r['refine']!s:>5} collision {r['self_collision']!s:>5}: "
        f"p50 {r['p50_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms, pose RMSE {r['pose_rmse']:.2e}" for r in res["results"]))
    return 0


def _bench_json(module: str, fn: str, **kw):
    def run_(args) -> int:
        res = getattr(importlib.import_module(module), fn)(**{k: getattr(args, k) for k in kw})
        print(json.dumps(res) if args.json else json.dumps(res, indent=1))
        return 0

    return run_


def add_bench_args(b: argparse.ArgumentParser) -> None:
    from services.runtime.affinity import add_sched_args

    sub = b.add_subparsers(dest="target", required=True, metavar="TARGET")
    pl = sub.add_parser("planner", help="evaluating a candidate set (Table 5 grid, one core)")
    pl.add_argument("--repeats", type=int, default=300, help="plans per cell (default 300)")
    pl.add_argument("--evaluator", choices=("compiled", "numpy"), default="compiled", help="Riccati evaluator")
    pl.set_defaults(func=_bench_planner)
    sa = sub.add_parser("sampler", help="CVAE draw, filter, collision check and refinement")
    sa.add_argument("--repeats", type=int, default=300, help="draws per variant (default 300)")
    sa.set_defaults(func=_bench_sampler)
    pr = sub.add_parser("predictor", help="LSTM forecast (numpy and torch)")
    pr.add_argument("--repeats", type=int, default=300, help="forecasts (default 300)")
    pr.set_defaults(func=_bench_json("services.predictor.bench", "bench_predictor", repeats=1))
    po = sub.add_parser("pool", help="plan pool kinds (thread, process)")
    po.set_defaults(func=_bench_json("services.bench.planner", "bench_pool"))
    lo = sub.add_parser("loop", help="all services as processes, realtime: state -> command latency, missed steps")
    lo.add_argument("--rate", type=float, default=100.0, help="realtime rate in Hz (default 100)")
    lo.add_argument("--seconds", type=float, default=60.0, help="duration (default 60)")
    lo.add_argument("--method", default="PO-HU", help="planner method (default PO-HU)")
    lo.add_argument("--generator", default="cvae", help="sampler generator (default cvae)")
    lo.add_argument("--backend", default="nominal", help="predictor backend (default nominal)")
    lo.add_argument("--no-speculate", action="store_true", help="planner without the speculative candidate draw")
    lo.add_argument("--base-port", type=int, default=7450, help="mesh base port (default 7450)")
    lo.add_argument("--load", type=int, default=0, metavar="N",
                    help="N busy-loop processes at normal priority beside the services for the whole run (default 0)")
    lo.add_argument("--config", default=None, metavar="FILE", help="a darc up --config file for the services")
    lo.add_argument("--no-stall-monitor", action="store_true",
                    help="no stall monitor beside the services (default: one, at SCHED_FIFO 50 when permitted, "
                         "reports the machine's own late wake-ups as 'stalls')")
    add_sched_args(lo)
    lo.set_defaults(func=_bench_loop)
    ld = sub.add_parser("plan-load", help="concurrent clients querying the plan queryable at a fixed total rate")
    ld.add_argument("--clients", type=int, default=4, help="concurrent clients (default 4)")
    ld.add_argument("--rate", type=float, default=1000.0, help="total queries/s (default 1000)")
    ld.add_argument("--seconds", type=float, default=30.0, help="duration (default 30)")
    ld.add_argument("--workers", type=int, default=1, help="planner queryable workers (default 1)")
    ld.add_argument("--pool", choices=("thread", "process"), default="thread", help="planner pool kind")
    ld.add_argument("--base-port", type=int, default=7450, help="mesh base port (default 7450)")
    ld.set_defaults(func=_bench_plan_load)
    pt = sub.add_parser("plant", help="wall time of one control period (dt = 0.1 s) of each plant, one core")
    pt.add_argument("--repeats", type=int, default=500, help="control periods per plant (default 500)")
    pt.set_defaults(func=_bench_json("services.simulator.bench", "bench_plant", repeats=1))
    lo.add_argument("--plant", choices=("physics", "kinematic"), default="physics", help="simulated plant (default physics)")
    for sp in (pl, sa, pr, po, lo, ld, pt):
        sp.add_argument("--json", action="store_true", help="print the results as one JSON object")


# ---------------------------------------------------------------------------- the parser
def _mount(sub, name: str, help_: str, chosen: bool, add=None, func=None) -> argparse.ArgumentParser:
    """A subparser; its flags are added only when it is the chosen command (lazy imports)."""
    sp = sub.add_parser(name, help=help_, description=help_)
    if chosen and add is not None:
        add(sp)
    if func is not None:
        sp.set_defaults(func=func)
    return sp


def _mount_module(sub, name: str, module: str, help_: str, chosen: bool, service: bool = False):
    sp = sub.add_parser(name, help=help_, description=help_)
    if chosen:
        mod = importlib.import_module(module)
        mod.add_args(sp)
        sp.set_defaults(func=(lambda a, m=mod, p=sp: m.run(a, p)) if service else mod.run,
                        _service=service)
    return sp


def _mount_nested(sub, group: str, help_: str, targets: dict, chosen) -> None:
    g = sub.add_parser(group, help=help_, description=help_)
    gs = g.add_subparsers(dest="target", required=True, metavar="TARGET")
    for t, (module, h) in targets.items():
        _mount_module(gs, t, module, h, chosen(group, t))


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The whole ``darc`` parser; ``argv`` (the command line) decides which modules are imported
    to add their flags (all of them when None, e.g. for documentation)."""
    argv = list(argv) if argv is not None else None
    chosen = (lambda name: True) if argv is None else (lambda name: bool(argv) and argv[0] == name)
    chosen2 = (lambda g, t: True) if argv is None else (lambda g, t: argv[:2] == [g, t])
    p = Parser(prog="darc", description="DARC: disturbance-aware redundant control (Fetch co-transportation)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    from_launcher = lambda sp: importlib.import_module("services.launcher").add_args(sp)  # noqa: E731
    _mount(sub, "up", "start every service as its own process and run one episode", chosen("up"), from_launcher,
           lambda a: importlib.import_module("services.launcher").run(a))
    for name, (module, h) in SERVICES.items():
        _mount_module(sub, name, module, h, chosen(name), service=True)
    _mount(sub, "run", "one closed-loop episode in process (library only, no Zenoh)", chosen("run"), add_run_args, cmd_run)
    _mount(sub, "plan", "ask the running planner for a plan (JSON in, JSON out)", chosen("plan"), add_plan_args, cmd_plan)
    _mount(sub, "health", "health of the running services", chosen("health"), add_health_args, cmd_health)
    _mount(sub, "model", "robot model facts", chosen("model"), add_model_args, cmd_model)
    _mount(sub, "bench", "benchmarks (timings; tests never assert them)", chosen("bench"), add_bench_args)
    for name, (module, h) in TOOLS.items():
        _mount_module(sub, name, module, h, chosen(name))
    for group, (h, targets) in NESTED.items():
        _mount_nested(sub, group, h, targets, chosen2)
    return p


def _exit_service(code: int) -> None:
    """Services end with os._exit: native threads (Zenoh, torch, BLAS) must not hang shutdown."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    if not getattr(args, "_service", False):
        logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                            format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        code = args.func(args)
    except Exception as exc:  # a user's mistake is one line (services.runtime.entry); a bug keeps its traceback
        from services.runtime.entry import user_error

        line = user_error(exc)
        if line is None:
            raise
        print(f"darc {args.command}: error: {line}", file=sys.stderr)
        code = 2
    if getattr(args, "_service", False):
        _exit_service(int(code or 0))
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
