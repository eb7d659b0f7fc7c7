"""Per-message timestamps on the camera -> setpoint path of every agent process, for
tests/bench/bench_latency_hops.py only (it puts this directory on the children's PYTHONPATH and
sets SB_LAT_TRACE to an output directory; without SB_LAT_TRACE nothing is patched).

For each camera message an agent ticks on, wall time (time.time()) at: its zenoh callback
(Inbox.on_camera entry), the step that ticked (Agent.step entry: the loop's wake-up), the tick's
start (Agent._tick entry) and the send (the agent's own t_sent, recovered from its latency
series); with the SITL's t_wall_pub. Written as JSON lines per agent at Agent.close.
"""

import importlib.abc
import os
import sys
import time

_OUT = os.environ.get("SB_LAT_TRACE")


def _patch_inbox(mod):
    orig = mod.Inbox.on_camera

    def on_camera(self, msg, key):
        t = time.time()
        d = self.__dict__.setdefault("_trace_cb", {})
        if len(d) > 64:
            d.clear()
        d[msg.seq] = t
        return orig(self, msg, key)

    mod.Inbox.on_camera = on_camera


def _patch_controller(mod):
    Agent = mod.Agent
    orig_step, orig_tick, orig_close = Agent.step, Agent._tick, Agent.close

    def step(self):
        self._trace_step = time.time()
        return orig_step(self)

    def _tick(self):
        t_tick = time.time()
        cam = self.inbox.camera
        n0 = len(self.latencies)
        orig_tick(self)
        if cam is not None and len(self.latencies) > n0:
            t_cb = getattr(self.inbox, "_trace_cb", {}).get(cam.seq, float("nan"))
            rows = self.__dict__.setdefault("_trace_rows", [])
            rows.append((cam.seq, cam.t_wall_pub, t_cb, getattr(self, "_trace_step", float("nan")), t_tick,
                         cam.t_wall_pub + self.latencies[-1]))

    def close(self):
        rows = self.__dict__.get("_trace_rows", [])
        try:
            orig_close(self)
        finally:
            import json

            path = os.path.join(_OUT, f"agent{self.i}-{os.getpid()}.json")
            with open(path, "w") as f:
                json.dump({"agent": self.i, "rows": rows}, f)

    Agent.step, Agent._tick, Agent.close = step, _tick, close


_TARGETS = {"swarm_bridge.agent.inbox": _patch_inbox, "swarm_bridge.agent.controller": _patch_controller}


class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        patch = _TARGETS.get(name)
        if patch is None:
            return None
        for f in sys.meta_path:
            if f is self or not hasattr(f, "find_spec"):
                continue
            spec = f.find_spec(name, path, target)
            if spec is not None:
                break
        else:
            return None
        exec_orig = spec.loader.exec_module

        def exec_module(module):
            exec_orig(module)
            patch(module)

        spec.loader.exec_module = exec_module
        return spec


if _OUT:
    sys.meta_path.insert(0, _Finder())
