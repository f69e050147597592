"""Bridge service: DARC <-> a ROS 2 robot over rmw_zenoh, in place of the simulator.

Reads ``darc/<robot>/cmd`` (command) and, as the ROS 2 node ``darc_bridge``, the topics
``/joint_states`` (sensor_msgs/JointState), ``/odom`` (nav_msgs/Odometry) and the human handle
pose (geometry_msgs/PoseStamped, ``/human/handle_pose``). Writes ``darc/<robot>/human`` and
``darc/<robot>/state`` every period (``rate_hz``) and, to the robot, ``/cmd_vel``
(geometry_msgs/Twist) and the arm joint velocities (std_msgs/Float64MultiArray,
``/arm_velocity_controller/commands``). Safety and conversions: :mod:`services.bridge.core`;
wire format: :mod:`services.bridge.rmw_zenoh`; see ``docs/BRIDGE.md``.

One Zenoh session carries both sides: connect it to the DARC peers and to the ROS 2 Zenoh
router (``rmw_zenohd``, ``tcp/127.0.0.1:7447`` by default).
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from dataclasses import dataclass

from proto import keys
from services.bridge import rmw_zenoh
from services.bridge.core import BridgeConfig, BridgeCore, StampError, arm_velocities_from_u, twist_from_u
from services.runtime.config import add_service_args, config_from_args, service_parser, setup_logging
from services.runtime.service import Service
from services.runtime.affinity import SchedFields, add_sched_args
from services.runtime.transport import TransportConfig, add_transport_args, transport_from_args

log = logging.getLogger(__name__)

TWIST = "geometry_msgs/msg/Twist"
FLOAT64_ARRAY = "std_msgs/msg/Float64MultiArray"
JOINT_STATE = "sensor_msgs/msg/JointState"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"


@dataclass(frozen=True)
class BridgeServiceConfig(SchedFields):
    """robot : DARC key prefix. rate_hz, deadman_periods, stale_after, human_stale_after,
    torso : see :class:`services.bridge.core.BridgeConfig`. max_stamp_offset : a ROS message
    whose header stamp is further than this (s) from the bridge's wall clock, past or future, is
    rejected and counted as ``stamp`` in health (default 1 s: the clock offset of two
    NTP-synchronised hosts plus transport is far below it, a replayed or unsynchronised source is
    not; 0 turns the check off, for a robot on simulated time). domain_id : ROS_DOMAIN_ID.
    distro : humble, jazzy, kilted or rolling (type hashes in key expressions). attachment :
    'current' (rmw_zenoh >= Jazzy 0.2.4 / Humble 0.1.2 / Rolling 0.6.0) or 'legacy'.
    node, namespace : the bridge's ROS node. *_topic : ROS topics (fully qualified or relative
    to the namespace)."""

    robot: str = "fetch"
    rate_hz: float = 10.0
    deadman_periods: float = 2.0
    stale_after: float = 0.0
    human_stale_after: float = 0.0
    torso: float = 0.0
    max_stamp_offset: float = 1.0
    domain_id: int = 0
    distro: str = "jazzy"
    attachment: str = rmw_zenoh.ATTACHMENT_CURRENT
    node: str = "darc_bridge"
    namespace: str = "/"
    cmd_vel_topic: str = "/cmd_vel"
    arm_topic: str = "/arm_velocity_controller/commands"
    joint_states_topic: str = "/joint_states"
    odom_topic: str = "/odom"
    human_topic: str = "/human/handle_pose"

    def __post_init__(self):
        super().__post_init__()
        if self.distro not in rmw_zenoh.DISTROS:
            raise ValueError(f"distro: expected one of {sorted(rmw_zenoh.DISTROS)} but found {self.distro!r}")
        if not 0 <= self.domain_id <= 232:
            raise ValueError(f"domain_id: expected 0..232 but found {self.domain_id}")
        self.core()  # validate

    def core(self) -> BridgeConfig:
        return BridgeConfig(rate_hz=self.rate_hz, deadman_periods=self.deadman_periods, stale_after=self.stale_after,
                            human_stale_after=self.human_stale_after, torso=self.torso,
                            max_stamp_offset=self.max_stamp_offset)


class BridgeService(Service):
    """The Service shell, with the bridge's counters (stale, deadman, clipped ...) reported in
    ``health.rejected_by_reason`` under ``bridge_*`` and ``degraded`` while the state is stale."""

    core: BridgeCore | None = None

    def health(self) -> dict:
        h = super().health()
        if self.core is not None:
            m = dict(h["rejected_by_reason"])
            m.update({f"bridge_{k}": v for k, v in self.core.counters.as_map().items()})
            h["rejected_by_reason"] = m
        return h


def serve(cfg: BridgeServiceConfig, transport: TransportConfig, ready: threading.Event | None = None,
          stop: threading.Event | None = None) -> BridgeCore:
    """Run the bridge until SIGINT/SIGTERM (or ``stop`` is set); returns the core (counters)."""
    core = BridgeCore(cfg.core())
    lock = threading.Lock()
    with BridgeService("bridge", cfg.robot, transport, sched=cfg.scheduling()) as svc:
        svc.core = core
        svc.install_signal_handlers()
        put_state = svc.publisher(keys.state(cfg.robot), "robot_state")
        put_human = svc.publisher(keys.human(cfg.robot), "human_pose")

        def on_command(msg: dict) -> None:
            with lock:
                core.on_command(msg, time.monotonic())

        svc.subscribe(keys.command(cfg.robot), "command", on_command, inline=True)

        node = rmw_zenoh.RosNode(svc.session, cfg.node, cfg.namespace, cfg.domain_id, cfg.distro, cfg.attachment)

        def ros_handler(fn, topic: str):
            def handle(msg: dict, _att) -> None:
                try:
                    with lock:
                        fn(msg, time.monotonic(), time.time())
                except StampError as exc:
                    svc.reject("stamp", f"{topic}: {exc}")
                    return
                svc.count_in()
            return handle

        def ros_error(reason: str, text: str) -> None:
            svc.reject(reason, text)

        twist_pub = node.publisher(cfg.cmd_vel_topic, TWIST)
        arm_pub = node.publisher(cfg.arm_topic, FLOAT64_ARRAY)
        for topic, typename, fn in ((cfg.joint_states_topic, JOINT_STATE, core.on_joint_state),
                                    (cfg.odom_topic, ODOMETRY, core.on_odometry),
                                    (cfg.human_topic, POSE_STAMPED, core.on_human)):
            node.subscription(topic, typename, ros_handler(fn, topic), on_error=ros_error)
        log.info("bridge: ROS node %s (domain %d, %s), %s -> %s", node.name, cfg.domain_id, cfg.distro,
                 twist_pub.key, arm_pub.key)
        svc.ready()
        if ready is not None:
            ready.set()
        t0 = time.monotonic()
        period = cfg.core().period
        next_tick = t0
        was_stale = False
        try:
            while not svc.stopping and not (stop is not None and stop.is_set()):
                now = time.monotonic()
                with lock:
                    tick = core.tick(now, now - t0)
                twist_pub.publish(twist_from_u(tick.u))
                arm_pub.publish(arm_velocities_from_u(tick.u))
                svc.count_out()
                svc.count_out()
                if tick.human is not None:
                    put_human(tick.human)
                if tick.state is not None:
                    put_state(tick.state)
                if tick.stale != was_stale:
                    svc.degraded_reason = "robot state stale" if tick.stale else ""
                    (log.warning if tick.stale else log.info)("bridge: robot state %s", "stale: withheld" if tick.stale else "fresh again")
                    was_stale = tick.stale
                next_tick = svc.wait_tick(next_tick, period)
            # leave the robot stopped
            for _ in range(3):
                twist_pub.publish(twist_from_u([0.0] * 9))
                arm_pub.publish(arm_velocities_from_u([0.0] * 9))
                time.sleep(0.02)
        finally:
            node.close()
    return core


def add_args(p: argparse.ArgumentParser) -> None:
    """The bridge's flags (config fields default to SUPPRESS: only typed flags override the file)."""
    add_service_args(p, "bridge")
    p.add_argument("--robot", help="DARC key prefix (default fetch)")
    p.add_argument("--rate", dest="rate_hz", type=float, help="state publishing rate (Hz; default 1/dt)")
    p.add_argument("--deadman-periods", dest="deadman_periods", type=float,
                   help="periods without a fresh command before the robot is stopped")
    p.add_argument("--stale-after", dest="stale_after", type=float, help="max age (s) of odom/joint states")
    p.add_argument("--torso", type=float, help="torso height (m) when /joint_states carries none")
    p.add_argument("--max-stamp-offset", dest="max_stamp_offset", type=float,
                   help="reject ROS messages whose header stamp is further than this (s) from now (default 1; 0: off)")
    p.add_argument("--domain-id", dest="domain_id", type=int, help="ROS_DOMAIN_ID of the robot's ROS 2 graph")
    p.add_argument("--distro", choices=sorted(rmw_zenoh.DISTROS), help="ROS 2 distribution (type hashes)")
    p.add_argument("--attachment", choices=(rmw_zenoh.ATTACHMENT_CURRENT, rmw_zenoh.ATTACHMENT_LEGACY),
                   help="rmw_zenoh attachment format")
    p.add_argument("--node", help="ROS node name of the bridge")
    p.add_argument("--namespace", help="ROS namespace")
    p.add_argument("--cmd-vel", dest="cmd_vel_topic", help="base velocity topic (geometry_msgs/Twist)")
    p.add_argument("--arm-topic", dest="arm_topic", help="arm joint velocity topic")
    p.add_argument("--joint-states", dest="joint_states_topic", help="sensor_msgs/JointState topic")
    p.add_argument("--odom", dest="odom_topic", help="nav_msgs/Odometry topic")
    p.add_argument("--human-topic", dest="human_topic", help="the human handle's pose topic")
    add_sched_args(p)
    add_transport_args(p)


def run(args: argparse.Namespace, parser: argparse.ArgumentParser | None = None) -> int:
    setup_logging("bridge", args.verbose)
    cfg = config_from_args(BridgeServiceConfig, args, "bridge", parser)
    core = serve(cfg, transport_from_args(args, "bridge"))
    log.info("bridge counters: %s", core.counters.as_map())
    return 0


def main(argv=None) -> int:
    p = service_parser("darc bridge", __doc__.splitlines()[0])
    add_args(p)
    return run(p.parse_args(argv), p)
