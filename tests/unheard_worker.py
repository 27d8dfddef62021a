"""``pac worker`` whose publications reach no replica for a while: what a worker whose links
to the replicas failed does (docs/protocol.md §7, "An unheard worker"), as a process.

Its first session hears the loop but publishes on a second session linked to nobody (its
probe answers and reports go nowhere); its second session is heard for ``--heard-reports N``
reports, then goes unheard the same way; from its third session on it is a plain worker. The
worker's own code (``pac.workers.service.main``) decides when to re-open.

    python tests/unheard_worker.py --heard-reports 100 --id j2 sim1 --run R --connect EP ...
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from split_bus import SplitBus  # tests/split_bus.py

from pac import runtime
from pac.bus import Bus, BusConfig, ZenohBus
from pac.workers import command
from pac.workers.service import main


def factory(heard_reports: int):  # type: ignore[no-untyped-def]
    """The bus of each (re-)opened session, as the module's docstring says."""
    opened = [0]

    def open_bus(cfg: BusConfig) -> Bus:
        opened[0] += 1
        if opened[0] >= 3:
            return ZenohBus(cfg)
        reports = [0]

        def heard(key: str) -> bool:
            if opened[0] == 1:
                return False
            if key.endswith("/report"):
                reports[0] += 1
            return reports[0] <= heard_reports

        hear = ZenohBus(cfg)
        try:
            return SplitBus(hear, ZenohBus(BusConfig()), heard)  # listens and connects nowhere
        except BaseException:
            hear.close()
            raise

    return open_bus


def run() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--heard-reports", type=int, required=True)
    command.add_arguments(p)
    args = p.parse_args()
    runtime.setup_logging(args.log_level, f"worker-{args.wid}")
    return main(command.config(args), runtime.stop_on_signals(), factory(args.heard_reports))


if __name__ == "__main__":
    sys.exit(run())
