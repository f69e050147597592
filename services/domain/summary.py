"""One episode summary for ``darc run --json`` (in process) and ``darc up --json`` (services):
the same keys, units in the names where they have one, the same cell naming.

The keys are :data:`SUMMARY_FIELDS` (documented in proto/README.md, "Episode summary"); a key
one runner cannot measure is present with ``None`` (JSON null), so both print the same set.
"""

from __future__ import annotations

from services.domain.errors import DarcValueError

SUMMARY_FIELDS: dict[str, str] = {
    "runner": "'run' (darc run: one process, no Zenoh) or 'up' (darc up: the services as processes)",
    "scenario": "trajectory: A or B",
    "cell": "the paper's cell: scenario and reference source, A_N (nominal path) or A_P (a predictor's forecast)",
    "predictor": "reference source: nominal, lstm, constant_velocity or hold",
    "plant": "kinematic (darc run, darc up --plant kinematic) or physics (pybullet)",
    "clock": "lockstep (darc run: always) or realtime",
    "method": "Table 3 method (PO-HU, ...)",
    "variant": "planner variant: darc or paper",
    "seed": "episode seed",
    "eta": "disturbance strength",
    "H": "planning horizon (steps)",
    "q_weight": "Q = q_weight I6",
    "steps": "control steps run",
    "total_cost": "C_total of eq. (20)",
    "tracking_error_m": "mean |p_ee - p_human| over steps 1..T (m)",
    "saturated_steps": "commands clipped by the plant's limits",
    "exceeded_steps": "darc run: plans whose command exceeds the joint limits; darc up: null",
    "missed_steps": "steps without a fresh command (realtime) or timed out (lockstep); darc run: 0",
    "degraded_steps": "steps whose command was marked degraded (no sampler or predictor); darc run: 0",
    "late_candidate_steps": "darc up realtime: commands planned on the current configuration because the candidate "
                            "set was late (the planner's candidate_wait); else 0",
    "missed_at": "darc up realtime: the first 50 missed steps, [{step, published_s (monotonic clock), latency_ms "
                 "(null: never answered), planner_ms (the planner's timings of its command)}]; else []",
    "plan_p50_ms": "the planner's time per step, median (ms)",
    "plan_p99_ms": "the planner's time per step, 99th percentile (ms)",
    "latency_p50_ms": "darc up: state published -> command received, median (ms); darc run: null",
    "latency_p99_ms": "darc up: the same, 99th percentile (ms); darc run: null",
    "planner_timings_ms": "{stage: {p50, p99}} of the planner's timings (ms); darc run: the total only",
    "contacts": "physics plant: contacts counted (self, ground, ...); else null",
    "exit_codes": "darc up: {service: exit code}; darc run: {}",
    "wall_s": "wall time of the episode (s)",
}


def cell_name(scenario: str, predictor: str) -> str:
    """'A_N' for the nominal reference, 'A_P' for a predictor's forecast (the paper's cells)."""
    return f"{scenario}_{'N' if predictor == 'nominal' else 'P'}"


def episode_summary(**values) -> dict:
    """The summary dict in :data:`SUMMARY_FIELDS` order; every key is required (None where the
    runner cannot measure it), any other key is an error."""
    missing = [k for k in SUMMARY_FIELDS if k not in values]
    extra = sorted(set(values) - set(SUMMARY_FIELDS))
    if missing or extra:
        raise DarcValueError(f"episode summary: expected the keys of SUMMARY_FIELDS but found missing {missing}, "
                             f"extra {extra}")
    return {k: values[k] for k in SUMMARY_FIELDS}


def summary_lines(s: dict) -> list[str]:
    """The human-readable form both runners print."""
    lat = ("" if s["latency_p50_ms"] is None else
           f"; state->command p50 {s['latency_p50_ms']:.2f} ms, p99 {s['latency_p99_ms']:.2f} ms")
    return [f"cell {s['cell']}  method {s['method']}  variant {s['variant']}  seed {s['seed']}  eta {s['eta']}  "
            f"H {s['H']}  Q {s['q_weight']:g} I6  ({s['plant']} plant, {s['clock']}, "
            f"{'in process' if s['runner'] == 'run' else 'services over Zenoh'})",
            f"total cost C_total (eq. 20): {s['total_cost']:.2f}",
            f"mean tracking error: {s['tracking_error_m'] * 1000:.2f} mm",
            f"steps {s['steps']}, missed {s['missed_steps']}, degraded {s['degraded_steps']}, clipped "
            f"{s['saturated_steps']}; plan p50 {s['plan_p50_ms']:.3f} ms, p99 {s['plan_p99_ms']:.3f} ms{lat}; "
            f"wall {s['wall_s']:.1f} s"]
