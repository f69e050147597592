"""``darc`` command line: one entry point, one subcommand per job.

    darc up --scenario A --method PO-HU --steps 500       the services as processes over Zenoh, one episode
    darc simulator|planner|sampler|predictor [flags]      one service
    darc run --scenario A --method PO-HU --steps 500      one closed-loop episode (in process)
    darc bench planner --json                             candidate-evaluation timings
    darc model info                                       f(theta) of the paper's 'Given' pose
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

import numpy as np

from services.domain.errors import DarcValueError

PAPER_GIVEN = {"x": 0.987, "y": 0.201, "z": 1.105, "roll": 1.266, "pitch": -0.046, "yaw": -0.093}


def _cmd_run(args: argparse.Namespace) -> int:
    from services.planner.core import PlannerConfig, default_drift
    from services.inprocess import EpisodeConfig, run_episode

    pc = PlannerConfig(method=args.method, H=args.horizon, q_weight=args.q, eta=args.eta,
                       solver=args.solver, evaluator=args.evaluator,
                       drift=args.drift or default_drift(args.predictor), generator=args.generator)
    cfg = EpisodeConfig(scenario=args.scenario, steps=args.steps, seed=args.seed, planner=pc, predictor=args.predictor)
    res = run_episode(cfg)
    out = {"scenario": args.scenario, "method": args.method, "seed": args.seed, "eta": args.eta,
           "H": args.horizon, "Q": f"{args.q} I6", **res.summary()}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"scenario {args.scenario}_{'N' if args.predictor == 'nominal' else 'P'}  method {args.method}  seed {args.seed}  eta {args.eta}  "
              f"H {args.horizon}  Q {args.q:g} I6  steps {out['steps']}")
        print(f"total cost C_total (eq. 20): {out['total_cost']:.2f}")
        print(f"mean tracking error: {out['tracking_error_m'] * 1000:.2f} mm")
        print(f"plan time per step: p50 {out['plan_p50_ms']:.3f} ms, p99 {out['plan_p99_ms']:.3f} ms; "
              f"commands clipped by the plant's limits: {out['saturated_steps']} steps")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.target == "loop":
        from services.launcher import bench_loop

        res = bench_loop(rate=args.rate, seconds=args.seconds, method=args.method, base_port=args.base_port,
                         generator=args.generator, backend=args.backend, speculate=not args.no_speculate)
        print(json.dumps(res) if args.json else
              f"{res['rate_hz']:g} Hz, {res['steps']} steps: missed {res['missed']}, state->command "
              f"p50 {res['p50_ms']:.2f} ms, p99 {res['p99_ms']:.2f} ms")
        return 0 if res.get("ok", True) else 1
    if args.target == "plan-load":
        from services.bench.plan_load import bench_plan_load

        res = bench_plan_load(clients=args.clients, rate=args.rate if args.rate != 100.0 else 1000.0,
                              seconds=args.seconds if args.seconds != 60.0 else 30.0, base_port=args.base_port,
                              workers=args.workers, pool=args.pool)
        print(json.dumps(res) if args.json else json.dumps(res, indent=1))
        return 0 if res["mismatched"] == 0 and res["lost"] == 0 and res["errors"] == 0 else 1
    if args.target == "pool":
        from services.bench.planner import bench_pool

        res = bench_pool()
        print(json.dumps(res) if args.json else json.dumps(res, indent=1))
        return 0
    if args.target == "sampler":
        from services.sampler.bench import bench_sampler

        res = bench_sampler(repeats=args.repeats)
        print(json.dumps(res) if args.json else "\n".join(
            f"samples {r['samples']:>4} refine {r['refine']!s:>5} collision {r['self_collision']!s:>5}: "
            f"p50 {r['p50_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms, pose RMSE {r['pose_rmse']:.2e}" for r in res["results"]))
        return 0
    if args.target == "predictor":
        from services.predictor.bench import bench_predictor

        res = bench_predictor(repeats=args.repeats)
        print(json.dumps(res) if args.json else json.dumps(res, indent=1))
        return 0
    if args.target == "planner":
        from services.bench.planner import bench_planner

        res = bench_planner(repeats=args.repeats, evaluator=args.evaluator)
        if args.json:
            print(json.dumps(res))
        else:
            print(f"evaluator {res['evaluator']}, {res['repeats']} repeats, one core: {res['pinned_one_core']}")
            print(f"{'N':>5} {'H':>4} {'p50 ms':>9} {'p99 ms':>9}")
            for r in res["results"]:
                print(f"{r['candidates']:>5} {r['horizon']:>4} {r['p50_ms']:>9.4f} {r['p99_ms']:>9.4f}")
    return 0


def _cmd_experiment(args: argparse.Namespace) -> int:
    if args.target == "cvae":
        from experiments import cvae_report as report

        argv = ["--json"] if args.json else []
        if args.quick:
            argv.append("--quick")
        return report.main(argv)
    if args.target == "predictor":
        from experiments import predictor_drift as drift, predictor_eval as evaluate

        res = evaluate.experiment_predictor(seeds=tuple(range(args.seeds)))
        if not args.no_loop:
            res["drift_closed_loop"] = drift.compare_drift(seeds=range(args.loop_seeds), steps=args.steps)
        if args.json:
            res.pop("markdown", None)
            print(json.dumps(res, default=float))
        else:
            print(evaluate.render_markdown(res))
            if "drift_closed_loop" in res:
                print()
                print(drift.render_markdown(res["drift_closed_loop"]))
    return 0


def _cmd_model(args: argparse.Namespace) -> int:
    from services.domain.robot import FetchModel
    from services.domain.scenario import THETA_GIVEN

    m = FetchModel(torso=args.torso)
    s = m.fk(np.array(THETA_GIVEN))
    ours = dict(zip(PAPER_GIVEN, (float(v) for v in s)))
    if args.json:
        print(json.dumps({"theta": THETA_GIVEN, "torso": args.torso, "ours": ours, "paper": PAPER_GIVEN}))
    else:
        print(f"f(theta) for the paper's Table 1 'Given' theta = {list(THETA_GIVEN)}, torso {args.torso} m")
        print(f"{'':>6} {'ours':>9} {'paper':>9}")
        for k in PAPER_GIVEN:
            print(f"{k:>6} {ours[k]:>9.4f} {PAPER_GIVEN[k]:>9.3f}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="darc", description="DARC: disturbance-aware redundant control")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="one closed-loop episode in process")
    r.add_argument("--scenario", choices=("A", "B"), default="A")
    r.add_argument("--method", default="PO-HU", help="PO-HU, PO-HU-1, pPO-HU, NPO-HU, PO-NHU, NPO-NHU")
    r.add_argument("--steps", type=int, default=500)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--eta", type=float, default=0.3, help="disturbance strength")
    r.add_argument("--horizon", "-H", type=int, default=8)
    r.add_argument("--q", type=float, default=1500.0, help="Q = q I6")
    r.add_argument("--solver", choices=("closed_form", "qp"), default="closed_form")
    r.add_argument("--evaluator", choices=("compiled", "numpy"), default="compiled")
    r.add_argument("--predictor", choices=("nominal", "lstm", "constant_velocity", "hold"), default="nominal",
                   help="reference source: nominal (N experiments) or lstm (P experiments)")
    r.add_argument("--drift", choices=("add", "mean"), default=None,
                   help="DESIGN decision 6; default: 'mean' with the LSTM (measured better), 'add' otherwise")
    r.add_argument("--generator", choices=("cvae", "cvae-raw", "nullspace"), default="cvae",
                   help="candidates of the PO methods")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=_cmd_run)

    b = sub.add_parser("bench", help="benchmarks")
    b.add_argument("target", choices=("planner", "loop", "pool", "predictor", "sampler", "plan-load"))
    b.add_argument("--clients", type=int, default=4, help="plan-load: concurrent clients")
    b.add_argument("--workers", type=int, default=1, help="plan-load: planner queryable workers")
    b.add_argument("--pool", choices=("thread", "process"), default="thread", help="plan-load: planner pool kind")
    b.add_argument("--rate", type=float, default=100.0, help="loop: realtime rate (Hz); plan-load: total queries/s (default 1000)")
    b.add_argument("--seconds", type=float, default=60.0, help="loop: duration (plan-load default 30)")
    b.add_argument("--method", default="PO-HU", help="loop: planner method")
    b.add_argument("--generator", default="cvae", help="loop: sampler generator")
    b.add_argument("--backend", default="nominal", help="loop: predictor backend (nominal, lstm, ...)")
    b.add_argument("--no-speculate", action="store_true", help="loop: planner without the speculative candidate draw")
    b.add_argument("--base-port", type=int, default=7450)
    b.add_argument("--json", action="store_true")
    b.add_argument("--repeats", type=int, default=300)
    b.add_argument("--evaluator", choices=("compiled", "numpy"), default="compiled")
    b.set_defaults(func=_cmd_bench)

    e = sub.add_parser("experiment", help="regenerate the paper's evaluations")
    e.add_argument("target", choices=("predictor", "cvae", "table3"),
                   help="table3: darc experiment table3 --help (Tables 3-5, Figures 5-6)")
    e.add_argument("--quick", action="store_true", help="cvae: a small run (for tests)")
    e.add_argument("--json", action="store_true")
    e.add_argument("--seeds", type=int, default=10, help="predictor: seeds of realised A/B paths")
    e.add_argument("--loop-seeds", type=int, default=5, help="predictor: closed-loop seeds for the drift comparison")
    e.add_argument("--steps", type=int, default=500)
    e.add_argument("--no-loop", action="store_true", help="predictor: skip the closed-loop drift comparison")
    e.set_defaults(func=_cmd_experiment)

    from services.launcher import add_args as add_up_args

    u = sub.add_parser("up", help="start every service as its own process and run one episode")
    add_up_args(u)
    u.set_defaults(func=_cmd_up)
    for name in SERVICE_MAINS:
        sub.add_parser(name, help=f"run the {name} service (darc {name} --help)", add_help=False)
    sub.add_parser("worker", help="experiment worker over Zenoh (darc worker --connect HOST:PORT)", add_help=False)
    sub.add_parser("certs", help="darc certs --out DIR: test CA + certificates for the secure profile", add_help=False)
    sub.add_parser("dataset", help="darc dataset cvae --samples N --seed S --out FILE.npz (DESIGN decision 7)",
                   add_help=False)
    sub.add_parser("train", help="retrain a shipped model: darc train cvae|lstm [flags] (see models/*/card.json)",
                   add_help=False)

    q = sub.add_parser("plan", help="ask the running planner for a plan (JSON in, JSON out)")
    q.add_argument("--json", required=True, help="plan_request as a JSON object, e.g. '{\"theta0\": [...], \"base\": [0,0,0]}'")
    q.add_argument("--robot", default="fetch")
    q.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to connect to (default: every service of the embedded mesh on loopback)")
    q.add_argument("--timeout", type=float, default=3.0)
    q.add_argument("--secure", default=None, metavar="CERTS_DIR", help="secure profile (client identity)")
    q.set_defaults(func=_cmd_plan)

    h = sub.add_parser("health", help="health of the running services")
    h.add_argument("services", nargs="*")
    h.add_argument("--robot", default="fetch")
    h.add_argument("--connect", action="append", default=None, metavar="ENDPOINT")
    h.add_argument("--timeout", type=float, default=2.0)
    h.add_argument("--secure", default=None, metavar="CERTS_DIR", help="secure profile (client identity)")
    h.set_defaults(func=_cmd_health)

    m = sub.add_parser("model", help="robot model facts")
    m.add_argument("what", choices=("info",))
    m.add_argument("--torso", type=float, default=0.0)
    m.add_argument("--json", action="store_true")
    m.set_defaults(func=_cmd_model)
    return p


TRAIN_MAINS = {"cvae": "services.sampler.train", "lstm": "services.predictor.train"}

SERVICE_MAINS = {
    "simulator": "services.simulator.service",
    "planner": "services.planner.service",
    "sampler": "services.sampler.service",
    "predictor": "services.predictor.service",
}


def _cmd_plan(args: argparse.Namespace) -> int:
    from services.client import PlanError, PlannerClient

    with PlannerClient(robot=args.robot, connect=args.connect, timeout=args.timeout, secure=args.secure) as c:
        try:
            reply = c.plan_json(args.json)
        except PlanError as exc:
            print(f"darc plan: {exc}", file=sys.stderr)
            return 1
    print(json.dumps(reply))
    return 0 if reply.get("kind") == "plan_reply" else 1


def _cmd_health(args: argparse.Namespace) -> int:
    from services.client import PlanError, PlannerClient

    out = {}
    with PlannerClient(robot=args.robot, connect=args.connect, timeout=args.timeout, secure=args.secure) as c:
        for name in args.services or c.alive():
            try:
                out[name] = c.health(name)
            except (PlanError, ValueError) as exc:
                out[name] = {"error": str(exc)}
    print(json.dumps(out))
    return 0 if all("error" not in v for v in out.values()) else 1


def _cmd_up(args: argparse.Namespace) -> int:
    from services.launcher import run

    return run(args)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    import importlib

    if argv and argv[0] in SERVICE_MAINS:  # darc <service> [flags]: the service's own parser
        return importlib.import_module(SERVICE_MAINS[argv[0]]).main(argv[1:])
    if len(argv) >= 2 and argv[0] == "train" and argv[1] in TRAIN_MAINS:  # darc train cvae|lstm [flags]
        importlib.import_module(TRAIN_MAINS[argv[1]]).train_main(argv[2:])
        return 0
    if len(argv) >= 2 and argv[0] == "experiment" and argv[1] == "table3":  # darc experiment table3 [flags]
        from experiments.table3 import main as table3_main

        return table3_main(argv[2:])
    if argv and argv[0] == "worker":  # darc worker [--connect EP]: takes experiment episodes over Zenoh
        import logging as _logging
        import os

        from experiments.worker import main as worker_main

        code = worker_main(argv[1:])
        _logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)  # native Zenoh threads must not hang interpreter shutdown
    if argv and argv[0] == "certs":  # darc certs [--out DIR]
        from services.runtime.certs import main as certs_main

        return certs_main(argv[1:])
    if len(argv) >= 2 and argv[0] == "dataset" and argv[1] == "cvae":  # darc dataset cvae [flags]
        from services.sampler.dataset import main as dataset_main

        return dataset_main(argv[2:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return args.func(args)
    except DarcValueError as exc:
        print(f"darc: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
