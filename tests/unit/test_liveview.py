"""Tests of the rich live view, the summary table and the plain status line."""

from __future__ import annotations

import io
import logging

import pytest
from rich.console import Console

from groundstation.app import liveview
from groundstation.app.liveview import LiveView, format_status_line, print_summary, render, summary_table
from groundstation.app.status import AgentStatus, StatusSnapshot, TargetStatus


def make_console() -> Console:
    return Console(record=True, width=140, file=io.StringIO())


def text_of(renderable: object) -> str:
    console = make_console()
    console.print(renderable)
    return console.export_text()


@pytest.fixture
def snapshot() -> StatusSnapshot:
    return StatusSnapshot(
        tick=120,
        steps=300,
        t_s=12.0,
        mode="lockstep",
        wall_s=3.25,
        targets=(TargetStatus("target", 1.234, -0.5, 1.2, -0.45, 0.0412, 0.2104, "ok", 0.8123, 2),),
        agents=(
            AgentStatus("uav-alpha", "target", 3.2, -0.5, 2.0123, 0.31, -0.12, "velocity"),
            AgentStatus("uav-bravo", "target", -0.8, -0.5, None, -0.3, 0.1, "hold"),
        ),
        events=tuple(f"tick {i}: event number {i}" for i in range(10)),
        published=1200,
        received=1190,
        rejected=7,
        realtime_factor=3.75,
    )


def test_render_shows_key_values(snapshot: StatusSnapshot) -> None:
    out = text_of(render(snapshot))
    for needle in (
        "120/300",
        "40.0 %",
        "12.00 s",
        "lockstep",
        "3.75",
        "uav-alpha",
        "uav-bravo",
        "0.041",
        "0.210",
        "2.01",
        "dropout",
        "hold",
        "ok",
        "rejected 7",
        "published 1200",
        "received 1190",
        "[m]",  # units in headers survive (not eaten as markup)
        "cmd vx [m/s]",
    ):
        assert needle in out, needle
    # only the last 6 events
    assert "event number 9" in out and "event number 4" in out
    assert "event number 3" not in out


def test_render_with_none_fields() -> None:
    snap = StatusSnapshot(
        tick=0,
        steps=None,
        t_s=float("nan"),
        mode="realtime",
        wall_s=0.0,
        targets=(TargetStatus("t[/bad]", None, None, None, None, None, None, None, None, 0),),
        agents=(AgentStatus("a1", None, float("nan"), None, None, None, None, None),),
        events=("[bold]not markup[/nope]",),
    )
    out = text_of(render(snap))
    assert "open-ended" in out
    assert "t[/bad]" in out
    assert "dropout" in out
    assert "[bold]not markup[/nope]" in out
    assert "rejected 0" in out
    assert text_of(render(StatusSnapshot(tick=3, steps=10, t_s=0.3, mode="lockstep", wall_s=0.1)))


def test_health_and_error_colours() -> None:
    assert liveview._health_text("ok").style == "green"
    assert liveview._health_text("unexcited").style == "yellow"
    assert liveview._health_text("no_data").style == "bold red"
    assert liveview._err_text(0.1, liveview.EST_ERR_WARN_M).style == "green"
    assert liveview._err_text(0.2, liveview.EST_ERR_WARN_M).style == "yellow"
    assert liveview._err_text(0.39, liveview.AS_ERR_WARN_M).style == "green"
    assert liveview._err_text(5.0, liveview.AS_ERR_WARN_M).style == "bold red"
    assert liveview._mode_text("land").style == "bold red"


def test_liveview_updates_and_stops(snapshot: StatusSnapshot) -> None:
    console = make_console()
    with LiveView(console=console) as view:
        for _ in range(5):
            view.update(snapshot)
        assert view.enabled
    assert view.enabled
    assert "uav-alpha" in console.export_text()


def test_liveview_swallows_render_errors(
    snapshot: StatusSnapshot, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    calls = []

    def boom(snap: StatusSnapshot) -> None:
        calls.append(snap)
        raise RuntimeError("render exploded")

    monkeypatch.setattr(liveview, "render", boom)
    with caplog.at_level(logging.WARNING, logger="groundstation.app.liveview"), \
            LiveView(console=make_console()) as view:
        view.update(snapshot)  # must not raise
        assert not view.enabled
        view.update(snapshot)  # disabled: no-op, no second log
        view.update(snapshot)
    assert len(calls) == 1
    logged = [r for r in caplog.records if r.name == "groundstation.app.liveview"]
    assert len(logged) == 1 and "render exploded" in logged[0].getMessage()


def test_liveview_without_context_and_bad_snapshot() -> None:
    view = LiveView(console=make_console())
    view.update(object())  # type: ignore[arg-type]  # not a snapshot at all
    assert not view.enabled
    view.stop()


FULL_SUMMARY = {
    "steps": 300,
    "dt_s": 0.1,
    "seed": 7,
    "agents": ["a1", "a2"],
    "targets": ["target"],
    "jumps": [0, 70, 170],
    "estimation_error_m": {"settled_max": 0.087, "settled_p95": 0.05, "rms": 0.4, "peak": 3.6},
    "as_error_m": {"settled_max": 0.412, "settled_p95": 0.3, "rms": None, "peak": 1.9},
    "recovery_ticks": [20, 35, None],
    "wall_s": 81.3,
    "realtime_factor": 0.37,
    "bus": {"published": 1000, "received": 990, "rejected": 4},
    "per_target": {
        "target": {
            "estimation_error_m": {"settled_max": 0.087, "settled_p95": 0.05, "rms": 0.4, "peak": 3.6},
            "as_error_m": {"settled_max": 0.412},
            "recovery_ticks": [20, 35, None],
        }
    },
    "outputs": {"errors": "runs/x/errors.png", "summary": "runs/x/summary.json"},
}


def test_print_summary_full() -> None:
    console = make_console()
    print_summary(FULL_SUMMARY, console=console)
    out = console.export_text()
    for needle in (
        "300",
        "a1, a2",
        "3 at k = 0, 70, 170",
        "0.087",
        "0.412",
        "0.12",
        "0.38",
        "median 27.5",
        "max 35",
        "1 never recovered",
        "published 1000",
        "rejected 4",
        "0.37",
        "runs/x/errors.png",
        "errors [m] vs paper",
    ):
        assert needle in out, needle


def test_print_summary_sparse_and_odd() -> None:
    for summary in (
        {},
        {"steps": 10},
        {"jumps": {"t1": [4, 9], "t2": []}, "recovery_ticks": [], "bus": None, "estimation_error_m": None},
        {"agents": "a1", "per_target": {"t1": None}, "outputs": {}, "recovery_ticks": [None, None]},
    ):
        out = text_of(summary_table(summary))
        assert "run summary" in out
        assert "0.12" in out and "0.38" in out
    assert "t1: 2 at k = 4, 9; t2: none" in text_of(summary_table({"jumps": {"t1": [4, 9], "t2": []}}))
    assert "2 never recovered" in text_of(summary_table({"recovery_ticks": [None, None]}))


def test_format_status_line(snapshot: StatusSnapshot) -> None:
    line = format_status_line(snapshot)
    assert line.startswith("tick 120/300 t=12.0s |e_hat|=0.041 m |e_s|=0.210 m health=ok")
    assert "dropouts=1" in line
    assert line.endswith("rejected=7")
    assert "\n" not in line

    bare = StatusSnapshot(tick=5, steps=None, t_s=0.5, mode="realtime", wall_s=0.1)
    assert format_status_line(bare) == "tick 5 t=0.5s rejected=0"

    two = StatusSnapshot(
        tick=1,
        steps=2,
        t_s=0.1,
        mode="lockstep",
        wall_s=0.0,
        targets=(
            TargetStatus("t1", None, None, 0.0, 0.0, None, None, "no_data", None, 0),
            TargetStatus("t2", 0.0, 0.0, 0.0, 0.0, 0.5, 0.25, "ok", 1.0, 2),
        ),
    )
    line = format_status_line(two)
    assert "[t1 |e_hat|=n/a |e_s|=n/a health=no_data]" in line
    assert "[t2 |e_hat|=0.500 m |e_s|=0.250 m health=ok]" in line
