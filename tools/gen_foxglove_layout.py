"""Generate docs/foxglove-layout.json: a Foxglove layout for the live view and for run recordings.

    python tools/gen_foxglove_layout.py            # rewrite it
    python tools/gen_foxglove_layout.py --check    # exit 1 if it is out of date

Built with the foxglove-sdk's own layout model (``foxglove.layouts``; the ``live`` extra), on
the thesis harness's topics (bridge/recording/live.py, bridge/recording/recorder.py):

* the cutting force, F_x, F_y, F_z against time (the load cell, as the thesis plots it);
* the DAQ's output, the predicted deflection (or depth) it sends the PMAC, against time;
* the PMAC's servo outputs and the encoder positions (the axes following the program);
* modes, commands and node states as bands; each bus's load; the nodes' notes.

Foxglove: *Layouts* → *Import from file*. In a recorded file the plot topics (``/plot/*``) are
absent: the same panels read ``/signals/*[:]`` with a message-path x-axis there
(docs/recording.md, "In Foxglove").
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import foxglove.layouts as fl  # noqa: E402

from bridge.recording.format import NOTE_TOPIC  # noqa: E402
from bridge.recording.live import PLOT_BUS_LOAD, PLOT_DEFLECTION, PLOT_FORCE  # noqa: E402
from protocols.wires import thesis_harness  # noqa: E402

OUT = REPO / "docs" / "foxglove-layout.json"


def _plot(title: str, series: list[tuple[str, str]]) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=v, label=label) for v, label in series], show_legend=True))


def layout() -> fl.Layout:
    h = thesis_harness()
    force, daq, servo, encoder = h.wire("force"), h.wire("daq_out"), h.wire("servo"), h.wire("encoder")
    force_plot = _plot(f"cutting force ({force.unit})", [(f"{PLOT_FORCE}.{c}", c) for c in force.channels])
    deflection = _plot(f"DAQ output: predicted deflection or depth ({daq.unit})",
                       [(f"{PLOT_DEFLECTION}.{c}", c) for c in daq.channels])
    servo_plot = _plot(f"PMAC servo outputs ({servo.unit})",
                       [(f"/signals/servo.{c}[0]", c) for c in servo.channels])
    encoder_plot = _plot(f"encoder positions ({encoder.unit})",
                         [(f"/signals/encoder.{c}[0]", c) for c in encoder.channels])
    load = _plot("bus load (fraction of each bus's time)", [(f"{PLOT_BUS_LOAD}.{b.name}", b.name) for b in h.buses])
    states = fl.StateTransitionsPanel(title="modes, commands, node states", config=fl.StateTransitionsConfig(paths=[
        fl.StateTransitionsSeries(value="/events/control.mode_label", label="mode"),
        fl.StateTransitionsSeries(value="/events/control.command_label", label="command"),
        *(fl.StateTransitionsSeries(value=f"/events/heartbeat_{n}.state_label", label=n)
          for n in ("pmac", "daq", "machine")),
    ]))
    notes = fl.LogPanel(title="notes", config=fl.LogConfig(topic_to_render=NOTE_TOPIC))

    def col(*items: tuple[float, fl.Content]) -> fl.SplitContainer:
        return fl.SplitContainer(direction="column", items=[fl.SplitItem(proportion=p, content=c) for p, c in items])

    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=col((2, force_plot), (2, deflection), (1, states))),
        fl.SplitItem(proportion=1, content=col((1, servo_plot), (1, encoder_plot), (1, load), (1, notes))),
    ]))


def render() -> str:
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="only check that the committed file is up to date")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        if not OUT.is_file() or OUT.read_text() != text:
            print(f"{OUT.relative_to(REPO)} is out of date: run python tools/gen_foxglove_layout.py", file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text)
    print(f"wrote {OUT.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
