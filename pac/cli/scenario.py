"""Show and check scenario files without running them (docs/scenarios.md).

SCENARIO is a built-in name (sim1, sim2) or a TOML file. A file needs only the hypothesis grid
and the truth; every other field has a default, the paper's value.

  show SCENARIO    the scenario as a TOML file with every field, its unit, meaning, rule and
                   default as comments; it loads back to the same scenario
  check SCENARIO   validate only: one line (hypotheses, truth segments, duration, ticks) and
                   exit 0, or the field, value and rule at fault and exit 2
  fields           the table of every field (the one in docs/scenarios.md), in Markdown

examples:
  pac scenario show sim1 > mine.toml      # a starting point with every field explained
  pac scenario check mine.toml
"""

from __future__ import annotations

import argparse

from pac.core import scenario


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True,
                           help="show, check or fields (each has its own --help)")
    for name, help_text in (("show", "print the scenario as a commented TOML file"),
                            ("check", "validate a scenario file without running it")):
        sub.add_parser(name, help=help_text).add_argument(
            "scenario", metavar="SCENARIO", help="built-in name (sim1, sim2) or TOML path")
    sub.add_parser("fields", help="the table of every field, in Markdown")


def run(args: argparse.Namespace) -> int:
    if args.action == "fields":
        print(fields_markdown(), end="")
        return 0
    sc = scenario.load(args.scenario)
    if args.action == "show":
        # another model's file is its own record (its [plant] and [hypotheses] are its own)
        text = scenario.to_toml(sc) if sc.model.is_paper else scenario.file_text(args.scenario)
        print(text, end="")
    else:
        print(check_line(args.scenario, sc))
    return 0


def check_line(spec: str, sc: scenario.Scenario) -> str:
    """The one-line verdict of ``pac scenario check``."""
    H, segments = len(sc.hypotheses), len(sc.truth)
    return (f"{spec}: ok: scenario {sc.name!r}, {H} {'hypothesis' if H == 1 else 'hypotheses'}, "
            f"{segments} truth segment{'' if segments == 1 else 's'}, {sc.duration:g} s, "
            f"{sc.steps} ticks")


def _is_value(f: scenario.Field) -> bool:
    """Whether the field's default is a value (printed as code), not words."""
    return not f.default_text and f.default is not scenario.REQUIRED


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def fields_markdown() -> str:
    """The field table of docs/scenarios.md, from :data:`pac.core.scenario.FIELDS`."""
    rows = ["| field | unit | default | rule | meaning |", "|---|---|---|---|---|"]
    for f in scenario.FIELDS:
        rows.append("| " + " | ".join(_cell(c) for c in (
            f"`{f.path}`", f.unit, f"`{f.default_doc}`" if _is_value(f) else f.default_doc,
            f.rule_text, f.meaning)) + " |")
    return "\n".join(rows) + "\n"
