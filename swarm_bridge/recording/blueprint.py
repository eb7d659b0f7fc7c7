"""The recording's rerun blueprint: the 3D view of /world beside the plots and the event log, the
views' queries, and how rerun 0.41 matches a query (a plain path, or a trailing `/**`).

The entity paths it shows are in swarm_bridge/recording/layout.py.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import rerun.blueprint as rrb

from .layout import SIM_TIME, TRAIL_WINDOW_S, TRAILS, WALL_TIME


# ---------------------------------------------------------------- blueprint

def eye(p_ned: np.ndarray) -> rrb.EyeControls3D:
    """A 3D eye on positions p_ned (n, 3): looking at their centroid from the south-west and above,
    far enough to see them all, NED up (-z) up. (Rerun's automatic eye frames whatever is drawn
    when the view first shows: at t = 0 that is only the world origin, not the swarm.)"""
    p = np.asarray(p_ned, float).reshape(-1, 3)
    c = p.mean(axis=0)
    r = max(1.5, float(np.max(np.linalg.norm(p - c, axis=1))))
    d = np.array([-1.0, -0.8, -0.7])
    return rrb.EyeControls3D(position=c + 3.0 * r * d / np.linalg.norm(d), look_target=c, eye_up=[0.0, 0.0, -1.0])


def blueprint(bus: bool = True, p_start: np.ndarray | None = None) -> rrb.Blueprint:
    """The 3D world beside the error, setpoint, latency and link plots; the event log below.
    bus=False (a batch simulation: no loop latency, no link) leaves the latency and link plots out.
    p_start (n, 3) NED: where the swarm starts, to point the 3D eye at (else rerun's automatic eye).

    Every query is a plain path or ends in `/**`, so it selects the same entities for any n."""
    errors = rrb.TimeSeriesView(origin="/metrics/log10", name="formation errors (log10)",
                                contents=["+ /metrics/log10"], plot_legend=rrb.PlotLegend("RightTop"))
    setpoints = rrb.TimeSeriesView(origin="/setpoints", name="setpoints (v m/s, w rad/s, body)",
                                   contents=["+ /setpoints/**"], plot_legend=rrb.PlotLegend(visible=False))
    latency = rrb.TimeSeriesView(origin="/latency", name="loop latency and period (ms)",
                                 contents=["+ /latency/**"], plot_legend=rrb.PlotLegend(visible=False))
    link = rrb.TimeSeriesView(origin="/link", name="link: stale, rejected, dropped, alive",
                              contents=["+ /link/**"], plot_legend=rrb.PlotLegend(visible=False))
    events = rrb.TextLogView(
        origin="/events", name="events", contents=["+ /events/**"],
        columns=rrb.TextLogColumns(
            timeline_columns=[rrb.encodings.TimelineColumn(SIM_TIME), rrb.encodings.TimelineColumn(WALL_TIME, visible=False),
                              rrb.encodings.TimelineColumn("log_time", visible=False)],
            text_log_columns=["EntityPath", "LogLevel", "Body"]))
    world = rrb.Spatial3DView(
        origin="/world", name="world (NED)", contents=["+ /world/**"],
        eye_controls=None if p_start is None else eye(p_start),
        overrides={"/" + TRAILS: rrb.VisibleTimeRanges(rrb.VisibleTimeRange(
            SIM_TIME, start=rrb.TimeRangeBoundary.cursor_relative(seconds=-TRAIL_WINDOW_S),
            end=rrb.TimeRangeBoundary.cursor_relative()))})
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(world, rrb.Vertical(errors, setpoints, *((latency, link) if bus else ())),
                           column_shares=[3, 2]),
            events, row_shares=[3, 1]),
        rrb.TimePanel(state="collapsed", timeline=SIM_TIME),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="expanded"),
    )


def view_queries(bp: rrb.Blueprint | None = None) -> list[tuple[str, str, str, list[str]]]:
    """Every view of the blueprint: (name, class, origin, query expressions)."""
    bp = blueprint() if bp is None else bp
    out: list[tuple[str, str, str, list[str]]] = []

    def walk(part) -> None:
        if isinstance(part, rrb.View):
            contents = part.contents
            exprs = [contents] if isinstance(contents, str) else list(contents)
            out.append((part.name, part.class_identifier, str(part.origin), [str(e) for e in exprs]))
        elif isinstance(part, rrb.Container):
            for c in part.contents:
                walk(c)

    for part in bp.root_container.contents if isinstance(bp.root_container, rrb.Container) else [bp.root_container]:
        walk(part)
    return out


def query_matches(exprs: Sequence[str], origin: str, entity: str) -> bool:
    """Whether rerun 0.41's entity filter `exprs` (lines "+ path", "- path", path "x/**" or "x")
    selects `entity`. `$origin` is substituted; the most specific matching rule wins, as rerun
    does. ValueError for a `*` anywhere but a trailing `/**` (rerun does not support it)."""
    entity = "/" + entity.strip("/")
    best: tuple[int, bool] | None = None
    for raw in exprs:
        e = raw.strip()
        include = not e.startswith("-")
        path = e[1:].strip() if e[:1] in "+-" else e
        path = path.replace("$origin", origin.rstrip("/") or "")
        if not path.startswith("/"):
            path = "/" + path
        rec = path.endswith("/**")
        base = path[:-3] if rec else path
        if "*" in base:
            raise ValueError(f"query {raw!r}: rerun 0.41 supports only a trailing /** wildcard")
        base = "/" + base.strip("/") if base.strip("/") else "/"
        if rec:
            hit = entity == base or entity.startswith(base.rstrip("/") + "/")
        else:
            hit = entity == base
        if hit:
            spec = (2 * len(base.strip("/").split("/")) if base != "/" else 0) + (0 if rec else 1)
            if best is None or spec >= best[0]:
                best = (spec, include)
    return bool(best and best[1])


# ---------------------------------------------------------------- statics
