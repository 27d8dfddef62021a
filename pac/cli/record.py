"""Record every sample of a running loop to an MCAP file, until Ctrl-C (SIGINT), SIGTERM or
--duration (docs/architecture.md §7).

Every publication on pac/<vehicle>/** is written as received, on one MCAP channel per key: the
message as JSON under its JSON Schema, a rejected payload on /pac/rejected with its bytes;
liveliness tokens appearing and vanishing on pac/<vehicle>/alive/** go to channels of their
own, and channels derived for plots (posterior per hypothesis, heading truth / estimate /
command, u and each worker's u_i, missed ticks, latency, ...) are written next to them, so
Foxglove opens the file and plots it (docs/foxglove.md). With --run only that run's messages
are recorded; without it a run after the first is warned of, once per run id (`pac figures`
then needs --run). It joins the loop as a zenoh client of the run's hub (default: connect to
tcp/127.0.0.1:7447), only subscribes, and holds the liveliness token
pac/<vehicle>/alive/recorder/recorder-<pid> (with --secure: .../recorder/<identity>). With
--scenario the loop's scenario (and its model's factory file, if it names one) is attached to
the file so that `pac figures` can rebuild the model and the desired control from the
recording alone, and the derived channels take its model's names and
units (default: the paper's heading, J and C). The file format
is described in pac/observe/recording.py.

examples:
  pac record --out run.mcap
  pac record --out run.mcap --scenario sim2 --connect tcp/10.231.0.1:7447
  pac record --out run.mcap --duration 30 && pac figures run.mcap
  pac record --out run.mcap --run r1 --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse

from pac import runtime
from pac.observe import recording


def add_arguments(p: argparse.ArgumentParser) -> None:
    runtime.add_options(p, recording.RecordConfig, first=False)
    runtime.add_bus_arguments(p)


def run(args: argparse.Namespace) -> int:
    runtime.setup_logging(args.log_level, "record")
    net = runtime.network(args)
    cfg = recording.RecordConfig(vehicle=net.vehicle, bus=runtime.bus_config(net),
                                 token_id=runtime.observer_token_id(net, "recorder"),
                                 **runtime.read_options(args, recording.RecordConfig))
    stats = recording.main(cfg, runtime.stop_on_signals())
    print(f"{cfg.out}: {stats.samples} samples on {stats.keys} keys as {stats.messages} "
          f"messages, {stats.liveliness_events} liveliness events, {stats.dropped} dropped; "
          f"runs: {', '.join(stats.runs) or 'none'}")
    return 0
