"""``darc up``'s configuration: every service's dataclass, resolved and validated before any
process starts.

One path, in this order (later wins):
1. each service's dataclass defaults;
2. the ``--config FILE`` tables: ``[episode]`` sets a shared field (scenario, seed, eta, ...)
   in every service that has it, ``[<service>]`` sets that service's fields;
3. the ``darc up`` flags the user typed (:data:`SHORTCUTS`: ``--method`` is ``[planner] method``,
   ``--seed`` is ``[simulator] seed`` and ``[planner] seed``, ...);
4. rules that follow from the others, applied only to fields nobody set (:func:`_derive`):
   the planner's drift from the predictor's backend (DESIGN decision 6); the planner's clock
   from the simulator's (realtime with the bridge), which sets how it takes its forecast
   (lockstep: this step's own; realtime: the newest, shifted); in lockstep the planner
   waits for the sampler and the forecast as long as it takes (30 s), in realtime for the forecast
   at most half the control period, for a (speculative) draw one period, and for a step's
   candidate set a quarter of it, taking a speculative set
   drawn within SPECULATE_TOL of the state's configuration, and the control path (simulator or
   bridge, planner; the sampler and predictor one below) runs under SCHED_FIFO at
   REALTIME_PRIORITY where the OS permits it; the planner puts its
   candidates in commands when a viewer records; the simulator waits for every started service.

The resolved tables are written to one TOML file that every service is started with
(``--config``), so ``darc <service> --config FILE`` by hand runs exactly what ``darc up`` ran;
``darc up --print-config`` prints that file.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib

from services.runtime.config import ConfigError, build, dump, field_names, load_file

CONFIG_CLASSES = {
    "simulator": "services.simulator.service:SimulatorConfig",
    "predictor": "services.predictor.service:PredictorConfig",
    "sampler": "services.sampler.service:SamplerConfig",
    "planner": "services.planner.service:PlannerServiceConfig",
    "bridge": "services.bridge.service:BridgeServiceConfig",
    "viz": "services.viz.service:VizConfig",
}

CONTROL_PATH = ("simulator", "bridge", "planner", "sampler", "predictor")
"""The services that ``--rt-priority``, ``--nice``, ``--cpus`` and ``--switch-interval`` apply to."""

SHORTCUTS: dict[str, tuple[str, tuple[tuple[str, str], ...]]] = {
    # darc up dest: (flag, ((service, field), ...))
    "robot": ("--robot", tuple((s, "robot") for s in CONFIG_CLASSES)),
    "scenario": ("--scenario", (("simulator", "scenario"), ("predictor", "scenario"))),
    "steps": ("--steps", (("simulator", "steps"), ("predictor", "steps"))),
    "seed": ("--seed", (("simulator", "seed"), ("planner", "seed"))),
    "eta": ("--eta", (("simulator", "eta"), ("planner", "eta"))),
    "horizon": ("--horizon", (("planner", "H"),)),
    "q": ("--q", (("simulator", "q_weight"), ("planner", "q_weight"))),
    "method": ("--method", (("planner", "method"),)),
    "variant": ("--variant", (("planner", "variant"),)),
    "drift": ("--drift", (("planner", "drift"),)),
    "speculate": ("--no-speculate", (("planner", "speculate"),)),
    "backend": ("--backend", (("predictor", "backend"),)),
    "generator": ("--generator", (("sampler", "generator"),)),
    "clock": ("--clock", (("simulator", "clock"), ("planner", "clock"))),
    "rate": ("--rate", (("simulator", "rate_hz"), ("bridge", "rate_hz"))),
    "plant": ("--plant", (("simulator", "plant"),)),
    "latency": ("--latency", (("simulator", "latency"),)),
    "encoder_noise": ("--encoder-noise", (("simulator", "encoder_noise"),)),
    "trace": ("--trace", (("simulator", "trace"),)),
    "max_missed": ("--max-missed", (("simulator", "max_missed"),)),
    "record": ("--record", (("viz", "record"),)),
    "spawn": ("--spawn", (("viz", "spawn"),)),
    **{name: (flag, tuple((s, name) for s in CONTROL_PATH)) for name, flag in (
        ("rt_priority", "--rt-priority"), ("nice", "--nice"), ("cpus", "--cpus"), ("switch_interval", "--switch-interval"),
        ("cpu_latency_us", "--cpu-latency"))},
}
"""The ``darc up`` flags that set service fields."""

SHARED = ("robot", "scenario", "steps", "seed", "eta", "q_weight", "dt", "alpha")
"""Fields that every service of one episode must agree on."""

LOCKSTEP_WAIT_S = 30.0
"""Lockstep planner waits for the sampler and the forecast (a loaded machine must not change
the result); realtime keeps the planner's own short waits and degrades instead."""


REALTIME_PRIORITY = 10
"""SCHED_FIFO priority in realtime of the services on the state -> command path (simulator or
bridge, planner); the sampler and the predictor, which feed it off that path (speculative
draws, the newest forecast), run one below, so a state preempts a draw. ``--rt-priority N``
sets N for all of them, ``--rt-priority 0`` the normal policy; where the OS refuses SCHED_FIFO a
service runs as before and says so in its log and health."""
REPORT_MATCH_S = 5.0
"""The simulator's ``report_wait`` under ``darc up``: how long it waits at the episode's end for
a subscriber to its episode report (the launcher's session, or another such as the viz's)."""
CANDIDATE_WAIT = 0.25
"""In realtime, the fraction of the control period a step waits for its candidate set."""
SPECULATE_TOL = 0.03
"""In realtime, the planner's speculate_tol (rad): how far a state may land from the predicted
integrate(theta0(k), u(k)) and still use the candidates drawn for that prediction. On the
physics plant the darc variant's states land 1.9e-3 to 2.5e-3 rad off at the median and at most
0.014 to 0.023 (``python -m experiments.servo_lag``, A and B, seeds 0-1, 500 steps; the paper
variant's up to 0.035, with outliers); 0.03 covers them (docs/REALTIME.md)."""


def config_class(service: str):
    mod, name = CONFIG_CLASSES[service].split(":")
    return getattr(importlib.import_module(mod), name)


class _Tables:
    """Raw values per service with where each came from (for error messages)."""

    def __init__(self, services: tuple[str, ...]):
        self.services = services
        self.values: dict[str, dict] = {s: {} for s in services}
        self.origin: dict[tuple[str, str], str] = {}

    def set(self, service: str, field: str, value, origin: str) -> None:
        if service in self.values:
            self.values[service][field] = value
            self.origin[(service, field)] = origin

    def is_set(self, service: str, field: str) -> bool:
        return field in self.values.get(service, {})

    def get(self, service: str, field: str):
        if self.is_set(service, field):
            return self.values[service][field]
        return getattr(config_class(service), field)  # the dataclass default


def _from_file(t: _Tables, path: str | None) -> None:
    data = load_file(path)
    known = set(CONFIG_CLASSES) | {"episode"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"--config {path}: expected tables among {sorted(known)} but found [{unknown[0]}]")
    for key, value in data.get("episode", {}).items():
        targets = [s for s in t.services if key in field_names(config_class(s))]
        if not targets:
            raise ConfigError(f"--config {path} [episode] {key}: expected a field of some service but found none")
        for s in targets:
            t.set(s, key, value, f"{path} [episode] {key}")
    for s in t.services:
        table = data.get(s, {})
        if not isinstance(table, dict):
            raise ConfigError(f"--config {path} [{s}]: expected a table but found {type(table).__name__}")
        for key, value in table.items():
            t.set(s, key, value, f"{path} [{s}] {key}")


def _from_flags(t: _Tables, a: argparse.Namespace) -> None:
    for dest, (flag, targets) in SHORTCUTS.items():
        if hasattr(a, dest):
            for s, field in targets:
                t.set(s, field, getattr(a, dest), flag)


def _derive(t: _Tables, a: argparse.Namespace) -> None:
    if "planner" in t.services and not t.is_set("planner", "drift"):
        from services.planner.core import default_drift

        t.set("planner", "drift", default_drift(t.get("predictor", "backend")), "the predictor's backend")
    if "planner" in t.services and not t.is_set("planner", "clock"):  # the planner runs on the episode's clock
        if "simulator" in t.services:
            t.set("planner", "clock", t.get("simulator", "clock"), "the simulator's clock")
        elif "bridge" in t.services:
            t.set("planner", "clock", "realtime", "a robot (the bridge) runs in real time")
    lockstep = "simulator" in t.services and t.get("simulator", "clock") == "lockstep"
    period = 1.0 / (t.get("simulator", "rate_hz") or 1.0 / t.get("simulator", "dt")) if "simulator" in t.services else None
    for field in ("sampler_timeout", "forecast_timeout"):
        if lockstep and not t.is_set("planner", field):
            t.set("planner", field, LOCKSTEP_WAIT_S, "--clock lockstep")
        elif period and field == "sampler_timeout" and not t.is_set("planner", field):
            # realtime: the draws are speculative, off the control path (candidate_wait bounds the step)
            t.set("planner", field, period, "--clock realtime: one control period")
        elif period and not t.is_set("planner", field):  # realtime: a silent peer costs a degraded step, never a missed one
            t.set("planner", field, period / 2, "--clock realtime: half the control period")
    if period and not lockstep and "planner" in t.services and not t.is_set("planner", "candidate_wait"):
        t.set("planner", "candidate_wait", period * CANDIDATE_WAIT, "--clock realtime: a quarter of the control period")
    for s in (s for s in CONTROL_PATH if s in t.services and not lockstep and not t.is_set(s, "rt_priority")):
        prio = REALTIME_PRIORITY if s in ("simulator", "bridge", "planner") else REALTIME_PRIORITY - 1
        t.set(s, "rt_priority", prio, "--clock realtime: SCHED_FIFO where permitted (docs/REALTIME.md)")
    if not lockstep and "planner" in t.services and not t.is_set("planner", "speculate_tol"):
        t.set("planner", "speculate_tol", SPECULATE_TOL, "--clock realtime: a plant's servo lag")
    if "viz" in t.services and not t.is_set("planner", "publish_candidates"):
        t.set("planner", "publish_candidates", True, "--record/--spawn")
    if "simulator" in t.services and not t.is_set("simulator", "wait_for"):
        others = [s for s in t.services if s != "simulator"]
        t.set("simulator", "wait_for", others, "the started services")
    if "simulator" in t.services and not t.is_set("simulator", "report_wait"):
        t.set("simulator", "report_wait", REPORT_MATCH_S, "darc up: its session reads the episode report")


def _build(t: _Tables) -> dict[str, object]:
    out = {}
    for s in t.services:
        out[s] = build(config_class(s), t.values[s], lambda k, s=s: t.origin.get((s, k), f"[{s}] {k}"))
    return out


def _check_shared(t: _Tables, cfgs: dict[str, object]) -> None:
    for field in SHARED:
        seen = [(s, getattr(c, field)) for s, c in cfgs.items() if field in field_names(type(c))]
        for s, v in seen[1:]:
            s0, v0 = seen[0]
            if v != v0:
                where = lambda svc: t.origin.get((svc, field), f"the default of [{svc}]")  # noqa: E731
                raise ConfigError(f"{field}: the services of one episode must agree, but {where(s0)} gives "
                                  f"{v0!r} and {where(s)} gives {v!r} (set it once in [episode])")


def resolve(a: argparse.Namespace, services: tuple[str, ...]) -> dict[str, object]:
    """Every started service's configuration (dataclass instances), validated; raises
    :class:`ConfigError` naming the flag or file entry that is wrong."""
    t = _Tables(services)
    _from_file(t, getattr(a, "config", None))
    _from_flags(t, a)
    _derive(t, a)
    cfgs = _build(t)
    _check_shared(t, cfgs)
    return cfgs


def render(cfgs: dict[str, object]) -> str:
    """The resolved configuration as one TOML file (every field of every started service)."""
    head = "# darc up: the resolved configuration of every service (darc <service> --config THIS_FILE)\n"
    return head + dump({s: dataclasses.asdict(c) for s, c in cfgs.items()})
