#!/usr/bin/env python
"""One ``roslaunch deepexplore_ros sim.launch`` mission through a real roscore, watched to its end.

Starts ``roscore`` on a free loopback port (its logs and ROS_HOME in a temporary directory),
launches ``sim.launch`` with the given map and arguments, and watches ``/explore/status`` (the
planner) and ``/sim_bridge/status`` (the simulated robot, whose explored share of the disc-reachable
area is ground truth the planner never sees) until the planner says ``done`` and stays so for
``--settle`` seconds, or ``--timeout`` passes. Prints one table row and writes a JSON record:

- ``explored``: the bridge's share when the planner first said done (and at the end);
- ``flaps``: how often the planner left ``done`` (the bar is none);
- ``transitions``: every state change of the planner with its reason;
- ``waypoints_hz``: waypoints published per second until done (the planner's rate);
- ``wall_s`` and ``distance_m`` at done.

    python scripts/ros_mission.py --map ../shared/maps/ros/warehouse.yaml --planner nearest --speed 4
    python scripts/ros_mission.py --map office:1:door_lattice=0,width_m=60,height_m=50,resolution=0.05 \\
        --json mission.json -- planner_frequency:=2.0

Extra ``name:=value`` arguments after ``--`` go to ``sim.launch`` as they are.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import xmlrpc.client
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def stop(procs: list[subprocess.Popen], grace: float = 8.0) -> None:
    """SIGINT each process group (roslaunch and rospy shut down cleanly on it), then SIGKILL."""
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + grace
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout=10)


class Watch:
    """The planner's and the bridge's status documents and the waypoint count, as they arrive."""

    def __init__(self, rospy, std_msgs, geometry_msgs) -> None:
        self.lock = threading.Lock()
        self.t0: float | None = None
        self.planner: dict | None = None
        self.bridge: dict | None = None
        self.states: list[tuple[float, str, str]] = []  # (s since start, state, why)
        self.waypoints = 0
        self.first_done: dict | None = None
        rospy.Subscriber("/explore/status", std_msgs.String, self._on_planner, queue_size=50)
        rospy.Subscriber("/sim_bridge/status", std_msgs.String, self._on_bridge, queue_size=50)
        rospy.Subscriber("/way_point", geometry_msgs.PointStamped, self._on_waypoint, queue_size=50)

    def now(self) -> float:
        return 0.0 if self.t0 is None else time.monotonic() - self.t0

    def _on_planner(self, msg) -> None:
        doc = json.loads(msg.data)
        with self.lock:
            if self.t0 is None:
                self.t0 = time.monotonic()
            self.planner = doc
            state = str(doc.get("state"))
            if not self.states or self.states[-1][1] != state:
                why = doc.get("transition") or doc.get("reason") or ""
                if isinstance(why, dict):
                    why = why.get("why", "")
                self.states.append((round(self.now(), 2), state, str(why)[:200]))
                if state == "done" and self.first_done is None:
                    b = self.bridge or {}
                    self.first_done = {"t_s": round(self.now(), 2), "explored": b.get("explored"),
                                       "distance_m": b.get("distance_m"), "waypoints": self.waypoints}

    def _on_bridge(self, msg) -> None:
        with self.lock:
            self.bridge = json.loads(msg.data)

    def _on_waypoint(self, msg) -> None:
        with self.lock:
            self.waypoints += 1

    def state(self) -> str | None:
        with self.lock:
            return self.states[-1][1] if self.states else None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--map", required=True, help="sim.launch's map: a map_server YAML or a built-in spec")
    ap.add_argument("--planner", default="nearest", help="planner spec (default nearest)")
    ap.add_argument("--speed", type=float, default=4.0, help="the simulated robot's speed, m/s (default 4)")
    ap.add_argument("--timeout", type=float, default=900.0, help="give up after this many seconds (default 900)")
    ap.add_argument("--settle", type=float, default=10.0,
                    help="seconds the planner must stay done before the mission ends (default 10)")
    ap.add_argument("--json", default=None, help="write the record here")
    args = ap.parse_args(argv)
    for a in extra:
        if ":=" not in a:
            ap.error(f"extra sim.launch arguments are name:=value, got {a!r}")

    sys.path.insert(0, str(REPO / "src"))
    from deepexplore.ros import RosUnavailable, import_ros_module, import_rospy
    try:
        rospy = import_rospy()
        std_msgs = import_ros_module("std_msgs.msg")
        geometry_msgs = import_ros_module("geometry_msgs.msg")
    except RosUnavailable as exc:
        print(f"ros_mission: {exc} (bash scripts/ros_deps.sh installs ROS 1)", file=sys.stderr)
        return 2

    root = Path(tempfile.mkdtemp(prefix="ros_mission-"))
    port = free_port()
    uri = f"http://127.0.0.1:{port}"
    env = dict(os.environ, ROS_MASTER_URI=uri, ROS_IP="127.0.0.1", ROS_HOSTNAME="127.0.0.1",
               ROS_HOME=str(root / "home"), ROS_LOG_DIR=str(root / "log"), PYTHONUNBUFFERED="1",
               ROS_PACKAGE_PATH=os.pathsep.join(filter(None, [str(REPO / "ros"), os.environ.get("ROS_PACKAGE_PATH")])),
               NUMBA_CACHE_DIR=os.environ.get("NUMBA_CACHE_DIR", str(REPO / ".numba_cache")),
               DEEPEXPLORE_PYTHON=sys.executable)
    procs: list[subprocess.Popen] = []
    core_log = open(root / "roscore.log", "wb")  # noqa: SIM115 - closed below
    launch_log = open(root / "roslaunch.log", "wb")  # noqa: SIM115 - closed below
    try:
        procs.append(subprocess.Popen(["roscore", "-p", str(port)], env=env, stdout=core_log,
                                      stderr=subprocess.STDOUT, start_new_session=True))
        master = xmlrpc.client.ServerProxy(uri)
        deadline = time.monotonic() + 60
        while True:
            try:
                master.getPid("/ros_mission")
                break
            except OSError:
                if time.monotonic() > deadline:
                    print(f"ros_mission: roscore -p {port} did not come up (log: {root / 'roscore.log'})",
                          file=sys.stderr)
                    return 1
                time.sleep(0.2)
        os.environ.update({k: env[k] for k in ("ROS_MASTER_URI", "ROS_IP", "ROS_HOSTNAME", "ROS_HOME",
                                                 "ROS_LOG_DIR")})
        rospy.init_node("ros_mission", anonymous=True, disable_signals=True)
        watch = Watch(rospy, std_msgs, geometry_msgs)
        cmd = ["roslaunch", "--wait", "deepexplore_ros", "sim.launch", f"map:={args.map}",
               f"planner:={args.planner}", f"speed:={args.speed}", "output:=log", *extra]
        procs.append(subprocess.Popen(cmd, env=env, stdout=launch_log, stderr=subprocess.STDOUT,
                                      start_new_session=True, cwd=REPO))
        t_start = time.monotonic()
        done_since: float | None = None
        end = "timeout"
        while time.monotonic() - t_start < args.timeout:
            time.sleep(0.5)
            if procs[-1].poll() is not None:
                end = f"roslaunch exited ({procs[-1].returncode})"
                break
            if watch.state() == "done":
                done_since = done_since or time.monotonic()
                if time.monotonic() - done_since >= args.settle:
                    end = "done"
                    break
            else:
                done_since = None
        with watch.lock:
            bridge = dict(watch.bridge or {})
            states = list(watch.states)
            first_done = watch.first_done
            waypoints = watch.waypoints
            mission_s = watch.now()
        flaps = sum(1 for a, b in zip(states, states[1:], strict=False) if a[1] == "done" and b[1] != "done")
        record = {"map": args.map, "planner": args.planner, "speed": args.speed, "extra": extra, "end": end,
                  "first_done": first_done, "explored_end": bridge.get("explored"),
                  "distance_end_m": bridge.get("distance_m"), "flaps": flaps, "transitions": states,
                  "waypoints": waypoints, "mission_s": round(mission_s, 1),
                  # while exploring: after done the planner has nothing to send
                  "waypoints_hz": (round(first_done["waypoints"] / first_done["t_s"], 2)
                                   if first_done and first_done["t_s"] > 0 else None),
                  "wall_s": round(time.monotonic() - t_start, 1), "logs": str(root)}
        if args.json:
            Path(args.json).write_text(json.dumps(record, indent=1))
        fd = first_done or {}
        print("| map | planner | end | explored at done | distance m | done at s | flaps | waypoints/s |")
        print("|---|---|---|---|---|---|---|---|")
        expl = fd.get("explored")
        dist = fd.get("distance_m")
        print(f"| {args.map} | {args.planner} | {end} | "
              f"{'-' if expl is None else f'{100 * expl:.2f} %'} | {'-' if dist is None else f'{dist:.1f}'} | "
              f"{fd.get('t_s', '-')} | {flaps} | {record['waypoints_hz']} |")
        return 0 if end == "done" and flaps == 0 else 1
    finally:
        try:
            rospy.signal_shutdown("mission over")
        except Exception:  # noqa: BLE001 - shutting down whatever state rospy is in
            pass
        stop(procs[1:])
        stop(procs[:1], grace=10.0)
        core_log.close()
        launch_log.close()


if __name__ == "__main__":
    sys.exit(main())
