"""The default trackside blueprint (layout as code, next to the logging in rerun_bridge.py).

    +--------------------+------------+-------------------+-------------------+
    | world: track,      | car view:  | sideslip β, ref   | road-wheel angle  |
    | trail, car,        | the car at | yaw rate r, ref   | engine torque     |
    | predicted horizon  | 5x scale,  | speed V, ref, eq  | brake torque      |
    |                    | heading up | lateral error     | rear wheel speed, |
    +-------------+------+------------+ rear slip angle   |   its demand      |
    | tangent     | controller,       |   demand γ_des    | rear force demand |
    | space       | gateway,          | friction μ        |                   |
    | (scaled)    | events | health   |                   |                   |
    +-------------+-------------------+-------------------+-------------------+

The time-series panels show the last 20 s of message time before the cursor (time since the
drive began: the live monitor counts from its first message, not the machine's clock).

The entity paths are the ones of DESIGN.md's "Rerun" section; `rerun_bridge.py` is the only code
that logs them, so the two files name them from the same constants (`ENTITY_*` / `PLOTS`).

Rerun's 2-D view draws y downwards (rerun issue #1387: ViewCoordinates are ignored in 2-D views).
The world (ISO 8855, y left) and the tangent space (phi_dot up) are therefore logged under a
static mirror transform at `world` / `tangent_space` (rerun_bridge.Y_UP). The car view draws the
same world entities in the car's own frame (`world/car/frame`: the car at the origin, its heading
up, left on the left), ~15 m across: the body's attitude against its velocity arrow (the sideslip),
the steered front wheels, the predicted horizon and the car where the predictor puts it.
The tangent space is
drawn scaled (x = r_dot / TS_SCALE[0], y = phi_dot / TS_SCALE[1]): its two quantities differ by
an order of magnitude, and one scale for both made the region a sliver; its own axes carry the
ticks in the true units.
"""

from __future__ import annotations

import rerun.blueprint as rrb
import rerun.blueprint.archetypes as rrba
import rerun.blueprint.encodings as rrbe

# Entity paths (DESIGN.md "Rerun"). Scalar plots: one entity per panel, one child per series.
WORLD = "world"
TRACK = "world/track"
CAR = "world/car"
CAR_FRAME = "world/car/frame"  # the car's frame (heading up on screen): the car view's origin
TRAIL = "world/trail"
PREDICTION = "world/prediction"
PREDICTED_CAR = "world/prediction/car"  # the car's outline at the end of the predictor's horizon
TANGENT_SPACE = "tangent_space"
TS_BOUNDARY = "tangent_space/boundary"
TS_FOLD = "tangent_space/fold"
TS_DEMAND = "tangent_space/demand"
TS_PROJECTED = "tangent_space/projected"
TS_SEGMENT = "tangent_space/correction"  # demand -> projected: what the projection took off
TS_AXES = "tangent_space/axes"
TS_NOTE = "tangent_space/note"  # outside the drift modes: says why the panel is empty
# display scale of the tangent space (rad/s^2, rad/s per display unit): the figure-eight's
# region spans about +-5.6 rad/s^2 and +-0.71 rad/s (1st-99th percentile of its boundary)
TS_SCALE = (6.0, 0.8)
STATUS = "status"
STATUS_MODE = "status/mode"
STATUS_GATEWAY = "status/gateway"  # live only (monitor service)
STATUS_HEALTH = "status/health"  # the services' heartbeats (live)
STATUS_EVENTS = "status/events"  # the mode timeline: the controller's mode, the gateway's state, the path segment
# the car view's extent in the car's frame [m] (x right, y down on screen: ahead is -y)
CAR_VIEW_X = (-7.0, 7.0)
CAR_VIEW_Y = (-10.0, 6.0)

# panel -> (title, series children). Units in the series names (SI, radians).
PLOTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "plots/sideslip": ("sideslip β [rad]", ("beta", "beta_ref")),
    "plots/yaw_rate": ("yaw rate r [rad/s]", ("r", "r_ref")),
    "plots/speed": ("speed V [m/s]", ("V", "V_ref", "V_eq")),
    "plots/lateral_error": ("lateral error e [m]", ("e_lat",)),
    "plots/steering": ("road-wheel angle δ [rad]", ("delta", "delta_cmd")),
    "plots/torque": ("engine torque τ [Nm]", ("tau", "tau_cmd")),
    "plots/brake": ("front brake torque [Nm]", ("brake", "brake_cmd")),
    "plots/wheel_speed": ("rear wheel speed ω [rad/s]", ("omega", "omega_des")),
    "plots/slip": ("rear slip angle demand γ_des [rad]", ("gamma_des",)),
    "plots/rear_force": ("rear force demand F_xr,des [N]", ("fxr_des",)),
    "plots/friction": ("friction μ: estimate, truth (sim)", ("mu_est", "mu_true")),
}
# the two columns of plots: the vehicle's motion, the actuators and the inner loop
PLOT_COLUMNS = (("plots/sideslip", "plots/yaw_rate", "plots/speed", "plots/lateral_error", "plots/slip",
                 "plots/friction"),
                ("plots/steering", "plots/torque", "plots/brake", "plots/wheel_speed", "plots/rear_force"))


def default_blueprint(*, plot_window_s: float | None = 20.0, collapse_panels: bool = False,
                      status_tab: str = "events") -> rrb.Blueprint:
    """The trackside layout. plot_window_s: the time-series panels show the last that many seconds
    of sim_time before the time cursor (None: the whole recording). status_tab: "events" or
    "health", the tab shown first below the gateway panel."""
    if status_tab not in ("events", "health"):
        raise ValueError(f"status_tab={status_tab!r}: expected 'events' or 'health'")
    time_ranges = None
    if plot_window_s is not None:
        time_ranges = rrb.VisibleTimeRange(
            "sim_time",
            start=rrb.TimeRangeBoundary.cursor_relative(seconds=-float(plot_window_s)),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )
    world = rrb.Spatial2DView(
        name="world (track frame, x east / y north) [m]",
        origin="/",
        contents=[f"+ {WORLD}/**"],
    )
    car_view = rrb.Spatial2DView(
        name="car view (heading up) [m]",
        origin=f"/{CAR_FRAME}",
        contents=[f"+ {WORLD}/**"],
        visual_bounds=rrb.VisualBounds2D(x_range=list(CAR_VIEW_X), y_range=list(CAR_VIEW_Y)),
    )
    tangent = rrb.Spatial2DView(
        name="tangent space (r_dot, phi_dot)",
        origin="/",
        contents=[f"+ {TANGENT_SPACE}/**"],
        visual_bounds=rrb.VisualBounds2D(x_range=[-1.3, 1.3], y_range=[-1.25, 1.25]),
    )
    events = rrb.TextLogView(name="events (mode, segment)", origin=STATUS_EVENTS, columns=rrba.TextLogColumns(
        text_log_columns=[rrbe.TextLogColumn("EntityPath", visible=False), rrbe.TextLogColumn("LogLevel"),
                          rrbe.TextLogColumn("Body")]))
    health = rrb.TextDocumentView(name="health", origin=STATUS_HEALTH)
    status = rrb.Vertical(
        rrb.TextDocumentView(name="controller", origin=STATUS_MODE),
        rrb.TextDocumentView(name="gateway", origin=STATUS_GATEWAY),
        rrb.Tabs(events, health, active_tab=0 if status_tab == "events" else 1),
        row_shares=[3, 4, 5],
    )
    # legends at the bottom left: the oldest data of the window, never the newest at the cursor
    legend = rrb.PlotLegend(visible=True, corner=rrb.Corner2D.LeftBottom)
    columns = [
        rrb.Vertical(*[rrb.TimeSeriesView(name=PLOTS[path][0], origin=path, time_ranges=time_ranges,
                                          plot_legend=legend) for path in col])
        for col in PLOT_COLUMNS
    ]
    layout = rrb.Horizontal(
        rrb.Vertical(
            rrb.Horizontal(world, car_view, column_shares=[3, 2]),
            rrb.Horizontal(tangent, status, column_shares=[2, 3]),
            row_shares=[4, 5],
        ),
        *columns,
        column_shares=[6, 3, 3],
    )
    return rrb.Blueprint(layout, auto_views=False, collapse_panels=collapse_panels)
