"""Terminal live view of a run (``rich``) and the end-of-run summary table.

Units shown: positions [m, world xy], ranges [m], commanded velocities [m/s], errors [m], times [s].

Nothing here may crash the flight loop: :class:`LiveView` catches every rendering or terminal error, logs it once
on the ``groundstation.app.liveview`` logger and switches itself off. :func:`format_status_line` is the plain-text
fallback for headless / non-TTY logs.
"""

from __future__ import annotations

import logging
import math
import statistics
import time
from collections.abc import Mapping
from types import TracebackType
from typing import Any

from rich import box
from rich.console import Console, Group, RenderableType
from rich.live import Live
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

from groundstation.app.status import AgentStatus, StatusSnapshot, TargetStatus

log = logging.getLogger("groundstation.app.liveview")

EST_ERR_WARN_M = 0.15
"""|e_hat| above this is shown as not settled (yellow; red above twice it) [m]."""
AS_ERR_WARN_M = 0.4
"""|e_s| above this is shown as not settled (yellow; red above twice it) [m]."""
PAPER_EST_ERR_BOUND_M = 0.12
"""The paper's settled bound on |e_hat| [m]."""
PAPER_AS_ERR_BOUND_M = 0.38
"""The paper's settled bound on |e_s| [m]."""

N_EVENTS = 6
"""Number of most recent events shown."""
REFRESH_HZ = 8.0
"""Live view refresh rate [Hz]."""

_NA = "—"
_HEALTH_STYLE = {"ok": "green", "unexcited": "yellow"}
_MODE_STYLE = {"velocity": "green", "hold": "bold yellow", "land": "bold red"}


# --------------------------------------------------------------------------------------------------------------
# formatting helpers
# --------------------------------------------------------------------------------------------------------------


def _finite(value: Any) -> float | None:
    """``value`` as a finite float, or None (None, NaN, inf, non-numbers)."""
    if value is None or isinstance(value, bool):
        return None
    try:
        f = float(value)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _num(value: Any, digits: int = 2) -> str:
    """Fixed-point number with ``digits`` decimals, or the n/a dash."""
    f = _finite(value)
    return _NA if f is None else f"{f:.{digits}f}"


def _xy(x: Any, y: Any, digits: int = 2) -> str:
    """``(x, y)`` pair, or the n/a dash when either is unknown."""
    if _finite(x) is None or _finite(y) is None:
        return _NA
    return f"({_num(x, digits)}, {_num(y, digits)})"


def _err_text(value: Any, warn_m: float) -> Text:
    """Error [m] with 3 decimals, green up to ``warn_m``, yellow up to twice it, red beyond."""
    f = _finite(value)
    if f is None:
        return Text(_NA, style="dim")
    style = "green" if f <= warn_m else "yellow" if f <= 2.0 * warn_m else "bold red"
    return Text(f"{f:.3f}", style=style)


def _health_text(health: str | None) -> Text:
    """Estimator health: ok green, unexcited yellow, anything else red."""
    if not health:
        return Text(_NA, style="dim")
    return Text(str(health), style=_HEALTH_STYLE.get(str(health), "bold red"))


def _mode_text(mode: str | None) -> Text:
    """Command mode: hold / land highlighted."""
    if not mode:
        return Text(_NA, style="dim")
    return Text(str(mode), style=_MODE_STYLE.get(str(mode), ""))


def _duration(seconds: Any) -> str:
    """Wall time as ``12.3 s`` or ``4:05.1`` (min:s) beyond a minute."""
    f = _finite(seconds)
    if f is None:
        return _NA
    if f < 60.0:
        return f"{f:.1f} s"
    minutes, sec = divmod(f, 60.0)
    return f"{int(minutes)}:{sec:04.1f}"


# --------------------------------------------------------------------------------------------------------------
# live view rendering
# --------------------------------------------------------------------------------------------------------------


def _header(snap: StatusSnapshot) -> RenderableType:
    """Tick / progress, sim time, mode, wall time and realtime factor on one line."""
    grid = Table.grid(padding=(0, 2))
    cells: list[RenderableType] = []
    steps = snap.steps if isinstance(snap.steps, int) and snap.steps > 0 else None
    if steps is not None:
        grid.add_column(no_wrap=True)
        grid.add_column(width=24, no_wrap=True)
        grid.add_column(no_wrap=True)
        done = max(0, min(int(snap.tick), steps))
        cells += [
            Text.assemble(("tick ", "bold"), (f"{snap.tick}/{steps}", "bold cyan")),
            ProgressBar(total=float(steps), completed=float(done), width=24),
            Text(f"{100.0 * done / steps:5.1f} %"),
        ]
    else:
        grid.add_column(no_wrap=True)
        cells.append(Text.assemble(("tick ", "bold"), (f"{snap.tick}", "bold cyan"), (" (open-ended)", "dim")))
    rtf = _finite(snap.realtime_factor)
    rest = Text.assemble(
        ("t = ", "bold"), (f"{_num(snap.t_s, 2)} s", ""),
        ("   mode ", "bold"), (str(snap.mode or _NA), "magenta"),
        ("   wall ", "bold"), (_duration(snap.wall_s), ""),
        ("   RTF ", "bold"), (_NA if rtf is None else f"{rtf:.2f}×", ""),
    )  # fmt: skip
    grid.add_column(no_wrap=True)
    cells.append(rest)
    grid.add_row(*cells)
    if snap.extra:
        extra = Text("  ".join(f"{k}={v}" for k, v in snap.extra.items()), style="dim")
        return Group(grid, extra)
    return grid


def _targets_table(targets: tuple[TargetStatus, ...]) -> Table:
    """One row per target: truth, estimate, errors, health."""
    table = Table(title="targets", title_justify="left", box=box.SIMPLE_HEAD, expand=False, pad_edge=False)
    table.add_column(Text("target"))
    table.add_column(Text("true (x, y) [m]"), justify="right")
    table.add_column(Text("estimate (x, y) [m]"), justify="right")
    table.add_column(Text("|ê| [m]"), justify="right")
    table.add_column(Text("|e_s| [m]"), justify="right")
    table.add_column(Text("health"))
    table.add_column(Text("λmin info"), justify="right")
    table.add_column(Text("agents"), justify="right")
    for t in targets:
        table.add_row(
            Text(str(t.id)),
            _xy(t.true_x_m, t.true_y_m),
            _xy(t.est_x_m, t.est_y_m),
            _err_text(t.est_err_m, EST_ERR_WARN_M),
            _err_text(t.as_err_m, AS_ERR_WARN_M),
            _health_text(t.health),
            _num(t.min_info_eig, 3),
            str(t.n_agents),
        )
    if not targets:
        table.add_row(Text("no targets yet", style="dim"), *([""] * 7))
    return table


def _agents_table(agents: tuple[AgentStatus, ...]) -> Table:
    """One row per agent: position, range (or dropout), last command."""
    table = Table(title="agents", title_justify="left", box=box.SIMPLE_HEAD, expand=False, pad_edge=False)
    table.add_column(Text("agent"))
    table.add_column(Text("target"))
    table.add_column(Text("x [m]"), justify="right")
    table.add_column(Text("y [m]"), justify="right")
    table.add_column(Text("range [m]"), justify="right")
    table.add_column(Text("cmd vx [m/s]"), justify="right")
    table.add_column(Text("cmd vy [m/s]"), justify="right")
    table.add_column(Text("mode"))
    for a in agents:
        rng = _finite(a.range_m)
        table.add_row(
            Text(str(a.id)),
            Text(str(a.target)) if a.target is not None else Text(_NA, style="dim"),
            _num(a.x_m),
            _num(a.y_m),
            Text("dropout", style="bold yellow") if rng is None else Text(f"{rng:.2f}"),
            _num(a.cmd_vx_mps),
            _num(a.cmd_vy_mps),
            _mode_text(a.cmd_mode),
        )
    if not agents:
        table.add_row(Text("no agents yet", style="dim"), *([""] * 7))
    return table


def _events(events: tuple[str, ...]) -> RenderableType:
    """The last :data:`N_EVENTS` events, oldest first."""
    recent = list(events)[-N_EVENTS:]
    text = Text()
    text.append("events\n", style="bold")
    if not recent:
        text.append("  (none)", style="dim")
    for i, ev in enumerate(recent):
        text.append(f"  {ev}", style="" if i == len(recent) - 1 else "dim")
        if i < len(recent) - 1:
            text.append("\n")
    return text


def _bus(snap: StatusSnapshot) -> Text:
    """Bus counters; rejected in red when non-zero."""
    rejected = int(snap.rejected or 0)
    return Text.assemble(
        ("bus ", "bold"),
        "published ", (f"{int(snap.published or 0)}", "cyan"),
        "   received ", (f"{int(snap.received or 0)}", "cyan"),
        "   rejected ", (f"{rejected}", "bold red" if rejected > 0 else "green"),
    )  # fmt: skip


def render(snapshot: StatusSnapshot) -> RenderableType:
    """The live view of one snapshot: header, targets table, agents table, recent events, bus counters."""
    return Group(
        _header(snapshot),
        _targets_table(tuple(snapshot.targets)),
        _agents_table(tuple(snapshot.agents)),
        _events(tuple(snapshot.events)),
        _bus(snapshot),
    )


class LiveView:
    """Context manager showing :func:`render` of the latest snapshot, refreshed at about 8 Hz.

    Rendering happens in the caller's thread (``rich.live.Live`` with auto refresh off), throttled to
    ``refresh_hz``, so every rendering error can be caught here: the first one is logged on the
    ``groundstation.app.liveview`` logger, the display is stopped and the view disables itself; later calls are no-ops.
    :meth:`update` never raises.

    Usage::

        with LiveView() as view:
            for snap in run:
                view.update(snap)
    """

    def __init__(self, console: Console | None = None, refresh_hz: float = REFRESH_HZ) -> None:
        """``console``: where to draw (default: a new stdout console); ``refresh_hz``: max redraw rate [Hz]."""
        self._console = console
        self._period_s = 1.0 / refresh_hz if refresh_hz > 0 else 0.0
        self._live: Live | None = None
        self._enabled = True
        self._last_draw = -math.inf
        self._pending: StatusSnapshot | None = None
        self.keys_help: str | None = None
        """Shown under the view: the operator's keys (:mod:`groundstation.app.keys`)."""
        self._notes: list[str] = []

    def note(self, text: str) -> None:
        """Show an operator message under the view (the last three are kept)."""
        self._notes = [*self._notes, f"{time.strftime('%H:%M:%S')} {text}"][-3:]

    @property
    def enabled(self) -> bool:
        """False once the view has switched itself off after an error."""
        return self._enabled

    def start(self) -> None:
        """Start drawing (done by ``__enter__``)."""
        if not self._enabled or self._live is not None:
            return
        try:
            console = self._console if self._console is not None else Console()
            self._console = console
            self._live = Live(
                Text("waiting for the first tick…", style="dim"),
                console=console,
                refresh_per_second=REFRESH_HZ,
                auto_refresh=False,
                transient=False,
            )
            self._live.start()
        except Exception as exc:  # noqa: BLE001 - visualisation must never stop the run
            self._disable(exc)

    def stop(self) -> None:
        """Draw the last snapshot (if not yet shown) and stop; never raises."""
        if self._enabled and self._pending is not None:
            self._draw(self._pending)
        live, self._live = self._live, None
        if live is not None:
            try:
                live.stop()
            except Exception as exc:  # noqa: BLE001 - visualisation must never stop the run
                self._disable(exc)

    def __enter__(self) -> LiveView:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    def update(self, snapshot: StatusSnapshot) -> None:
        """Show ``snapshot`` (redraws at most ``refresh_hz`` times a second); never raises."""
        if not self._enabled:
            return
        try:
            now = time.monotonic()
            if now - self._last_draw < self._period_s:
                self._pending = snapshot
                return
            self._last_draw = now
            self._draw(snapshot)
        except Exception as exc:  # pragma: no cover - _draw already guards; belt and braces  # noqa: BLE001 - visualisation must never stop the run
            self._disable(exc)

    def _draw(self, snapshot: StatusSnapshot) -> None:
        """Render and push one snapshot to the terminal; on error disable the view."""
        self._pending = None
        try:
            renderable = render(snapshot)
            if self.keys_help or self._notes:
                lines = [Text(f"keys: {self.keys_help}", style="bold")] if self.keys_help else []
                renderable = Group(renderable, *lines, *(Text(n, style="yellow") for n in self._notes))
            if self._live is not None:
                self._live.update(renderable, refresh=True)
        except Exception as exc:  # noqa: BLE001 - visualisation must never stop the run
            self._disable(exc)

    def _disable(self, exc: BaseException) -> None:
        """Switch off for good: stop the display and log the cause once."""
        if not self._enabled:
            return
        self._enabled = False
        self._pending = None
        live, self._live = self._live, None
        if live is not None:
            try:
                live.stop()
            except Exception:  # the terminal may be what failed; nothing more to do  # noqa: BLE001 - visualisation must never stop the run
                pass
        log.warning("live view disabled after an error: %s: %s", type(exc).__name__, exc, exc_info=exc)


# --------------------------------------------------------------------------------------------------------------
# end-of-run summary
# --------------------------------------------------------------------------------------------------------------


def _get(d: Any, key: str) -> Any:
    """``d[key]`` when ``d`` is a mapping, else None."""
    return d.get(key) if isinstance(d, Mapping) else None


def _list_str(items: Any, limit: int = 12) -> str:
    """Comma-separated items, shortened after ``limit``."""
    if items is None:
        return _NA
    if isinstance(items, str | int | float):
        return str(items)
    try:
        seq = list(items)
    except TypeError:
        return str(items)
    if not seq:
        return "none"
    head = ", ".join(str(x) for x in seq[:limit])
    return head + (f", … (+{len(seq) - limit})" if len(seq) > limit else "")


def _jumps_str(jumps: Any) -> str:
    """Jump ticks: a list, or a dict target -> list."""
    if isinstance(jumps, Mapping):
        if not jumps:
            return "none"
        return "; ".join(f"{tid}: {_count_list(v)}" for tid, v in jumps.items())
    return _count_list(jumps)


def _count_list(items: Any) -> str:
    """``n at k = a, b, c`` for a list of ticks."""
    if isinstance(items, list | tuple):
        return f"{len(items)} at k = {_list_str(items)}" if items else "none"
    return _list_str(items)


def _recovery_str(recovery: Any) -> str:
    """Recovery ticks as ``median / max / never recovered``."""
    if not isinstance(recovery, list | tuple):
        return _NA if recovery is None else str(recovery)
    if not recovery:
        return "no jumps"
    done = [float(r) for r in recovery if not isinstance(r, str) and _finite(r) is not None]
    late = sum(1 for r in recovery if isinstance(r, str))  # "too_close_to_end": not judged
    judged = len(recovery) - late
    never = judged - len(done)
    med = f"{statistics.median(done):g}" if done else _NA
    mx = f"{max(done):g}" if done else _NA
    never_txt = f"{never} never recovered" if never else "all recovered"
    late_txt = f"; {late} too close to the end to judge" if late else ""
    return f"median {med} / max {mx} ticks ({len(done)}/{judged} recovered; {never_txt}{late_txt})"


def _stat_cell(value: Any, bound: float | None = None) -> Text:
    """Error statistic [m] with 3 decimals; coloured against ``bound`` when given."""
    f = _finite(value)
    if f is None:
        return Text(_NA, style="dim")
    if bound is None:
        return Text(f"{f:.3f}")
    return Text(f"{f:.3f}", style="green" if f <= bound else "bold red")


def _kv(table: Table, key: str, value: Any) -> None:
    """Key / value row; plain strings are not parsed as rich markup."""
    table.add_row(Text(key), value if isinstance(value, Text) else Text(str(value)))


def _error_rows(table: Table, label: str, stats: Any, bound: float, end_section: bool = False) -> None:
    """One row of error statistics with the paper's bound beside the settled max."""
    settled_max = _get(stats, "settled_max")
    f = _finite(settled_max)
    verdict = (
        Text(_NA, style="dim")
        if f is None
        else (Text("within", style="green") if f <= bound else Text("above", style="bold red"))
    )
    table.add_row(
        Text(label),
        _stat_cell(settled_max, bound),
        _stat_cell(_get(stats, "settled_p95")),
        _stat_cell(_get(stats, "rms")),
        _stat_cell(_get(stats, "peak")),
        f"≤ {bound:.2f}",
        verdict,
        end_section=end_section,
    )


def summary_table(summary: dict) -> RenderableType:
    """The run summary (``summary.json`` dict): run facts, error statistics vs the paper, recovery, bus, outputs.

    Errors [m] are shown with the paper's settled bounds (|e_hat| ≤ 0.12 m, |e_s| ≤ 0.38 m); missing or malformed
    keys show as a dash instead of failing.
    """
    if not isinstance(summary, Mapping):
        summary = {}
    run = Table(title="run summary", title_justify="left", box=box.SIMPLE_HEAD, show_header=False, pad_edge=False)
    run.add_column(Text("item"), style="bold")
    run.add_column(Text("value"))

    steps, dt = _finite(summary.get("steps")), _finite(summary.get("dt_s"))
    steps_txt = _NA if steps is None else f"{int(steps)}"
    if steps is not None and dt is not None:
        steps_txt += f"  (dt {dt:g} s, {steps * dt:.1f} s simulated)"
    elif dt is not None:
        steps_txt += f"  (dt {dt:g} s)"
    per_target = summary.get("per_target")
    per_target = per_target if isinstance(per_target, Mapping) else {}
    _kv(run, "steps", steps_txt)
    _kv(run, "seed", summary.get("seed", _NA))
    _kv(run, "agents", _list_str(summary.get("agents")))
    _kv(run, "targets", _list_str(summary.get("targets")))
    _kv(run, "jumps", _jumps_str(summary.get("jumps")))
    _kv(run, "recovery", _recovery_str(summary.get("recovery_ticks")))
    for tid, sub in per_target.items():
        if _get(sub, "recovery_ticks") is not None:
            _kv(run, f"  {tid}", _recovery_str(_get(sub, "recovery_ticks")))
    rtf = _finite(summary.get("realtime_factor"))
    rtf_txt = _NA if rtf is None else f"{rtf:.2f}×"
    _kv(run, "wall time", f"{_duration(summary.get('wall_s'))}  (realtime factor {rtf_txt})")
    bus = summary.get("bus")
    rejected = _finite(_get(bus, "rejected"))
    _kv(
        run,
        "bus",
        Text.assemble(
            f"published {_num(_get(bus, 'published'), 0)}   received {_num(_get(bus, 'received'), 0)}   rejected ",
            (_num(rejected, 0), "dim" if rejected is None else "bold red" if rejected > 0 else "green"),
        ),
    )

    errors = Table(title=Text("errors [m] vs paper"), title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    errors.add_column(Text("error"))
    for name in ("settled max", "settled p95", "rms", "peak"):
        errors.add_column(Text(name), justify="right")
    errors.add_column(Text("paper"), justify="right")
    errors.add_column(Text(""))
    _error_rows(errors, "|ê| estimation", summary.get("estimation_error_m"), PAPER_EST_ERR_BOUND_M)
    _error_rows(errors, "|e_s| anti-sync", summary.get("as_error_m"), PAPER_AS_ERR_BOUND_M)
    if per_target:
        errors.add_section()
        for tid, sub in per_target.items():
            _error_rows(errors, f"  {tid} |ê|", _get(sub, "estimation_error_m"), PAPER_EST_ERR_BOUND_M)
            _error_rows(errors, f"  {tid} |e_s|", _get(sub, "as_error_m"), PAPER_AS_ERR_BOUND_M)

    parts: list[RenderableType] = [run, errors]
    outputs = summary.get("outputs")
    if isinstance(outputs, Mapping) and outputs:
        out = Table(title="outputs", title_justify="left", box=box.SIMPLE_HEAD, show_header=False, pad_edge=False)
        out.add_column(Text("name"), style="bold")
        out.add_column(Text("path"), overflow="fold")
        for name, path in outputs.items():
            out.add_row(Text(str(name)), Text(str(path)))
        parts.append(out)
    return Group(*parts)


def print_summary(summary: dict, console: Console | None = None) -> None:
    """Print :func:`summary_table` of ``summary`` to ``console`` (default: a new stdout console)."""
    (console if console is not None else Console()).print(summary_table(summary))


# --------------------------------------------------------------------------------------------------------------
# plain-text status line
# --------------------------------------------------------------------------------------------------------------


def _target_status(t: TargetStatus) -> str:
    """``|e_hat|=0.041 m |e_s|=0.210 m health=ok`` of one target."""
    e = _finite(t.est_err_m)
    s = _finite(t.as_err_m)
    e_txt = "n/a" if e is None else f"{e:.3f} m"
    s_txt = "n/a" if s is None else f"{s:.3f} m"
    return f"|e_hat|={e_txt} |e_s|={s_txt} health={t.health or 'n/a'}"


def format_status_line(snapshot: StatusSnapshot) -> str:
    """One plain-text line for headless logs.

    Example: ``tick 120/300 t=12.0s |e_hat|=0.041 m |e_s|=0.210 m health=ok rejected=0``; with several targets each
    one reads ``[id |e_hat|=... |e_s|=... health=...]``; ``dropouts=N`` is added when agents lack a range.
    """
    try:
        steps = snapshot.steps
        parts = [f"tick {snapshot.tick}/{steps}" if steps else f"tick {snapshot.tick}"]
        t = _finite(snapshot.t_s)
        parts.append(f"t={t:.1f}s" if t is not None else "t=n/a")
        targets = tuple(snapshot.targets)
        if len(targets) == 1:
            parts.append(_target_status(targets[0]))
        elif len(targets) <= 4:
            parts.extend(f"[{t.id} {_target_status(t)}]" for t in targets)
        else:  # many teams: the worst target only, so the line stays a line
            worst = max(targets, key=lambda t: _finite(t.est_err_m) or 0.0)
            parts.append(f"{len(targets)} targets, worst [{worst.id} {_target_status(worst)}]")
        dropouts = sum(1 for a in snapshot.agents if _finite(a.range_m) is None)
        if dropouts:
            parts.append(f"dropouts={dropouts}")
        parts.append(f"rejected={snapshot.rejected}")
        return " ".join(parts)
    except Exception as exc:  # a status line must never take the loop down either  # noqa: BLE001 - visualisation must never stop the run
        return f"tick {getattr(snapshot, 'tick', '?')} (status unavailable: {type(exc).__name__})"
