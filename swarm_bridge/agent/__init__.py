"""The per-vehicle controller: bus measurements -> per-agent law -> limits -> MAVLink setpoints.

One room per concern:
- core.py: `AgentCore`, agent i's pure per-tick computation (edge tables, law, limits, Share).
- pacer.py: `SimClock` (sim time from the bus Clock) and `Pacer` (control slots); pure.
- inbox.py: `Inbox`, what the agent has received (own Camera/Range, neighbours' Shares, Clock).
- bus_port.py: `BusPort`, its subscriptions and Share/State/Event publishers (`Subscriptions`
  shares subscribers by key among the agents of one process).
- link.py: `Link`, the vehicle-link contract, and `SetpointStream`; fake_link.py: `PerfectLink`,
  a vehicle that tracks every setpoint perfectly (tests, dry runs).
- lifecycle.py: the phases (`Phases`, `Startup`; a whole flight is swarm_bridge.flight) and the
  `Commander` around COMMAND_LONG.
- reports.py: `Reporter`, Share/State publishing and the flag Events.
- controller.py: `Agent`, which puts them together: `run()`, `step()`, `next_deadline()`.
- host.py: `AgentHost`, several agents in one process on shared wake-ups and subscriptions.
"""

from .controller import EXIT_FAILED, EXIT_HEARTBEAT_LOST, EXIT_OK, Agent, AgentOptions, HeartbeatLost, run_alone
from .core import MODES, AgentCore, AgentTables, ShareEntry, TickResult, quat_to_matrix
from .lifecycle import Stopped

__all__ = ["MODES", "AgentTables", "AgentCore", "TickResult", "ShareEntry", "AgentOptions", "Agent", "HeartbeatLost",
           "Stopped", "quat_to_matrix", "run_alone", "EXIT_OK", "EXIT_FAILED", "EXIT_HEARTBEAT_LOST"]
