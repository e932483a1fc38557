"""Write docs/cli.md, every `lidarnav` command and flag, from the argparse parsers.

    python scripts/cli_docs.py          (or `make docs`)

tests/test_cli_docs.py fails when docs/cli.md differs from what this prints, so run it after
changing a command's flags or help.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "cli.md"
COMMAND = "python scripts/cli_docs.py"


def _subcommands(parser: argparse.ArgumentParser) -> tuple[dict[str, argparse.ArgumentParser], dict[str, str]]:
    """The sub-parsers by name, and each one's one-line help."""
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices), {a.dest: a.help for a in sub._choices_actions}


def _invocation(action: argparse.Action, formatter: argparse.HelpFormatter) -> str:
    """How the argument is written: `--out CACHE`, `--expert, --no-expert`, `DRIVE [DRIVE ...]`."""
    if not action.option_strings:
        return formatter._format_args(action, action.dest)
    flags = ", ".join(action.option_strings)
    if action.nargs == 0:
        return flags
    return f"{flags} {formatter._format_args(action, action.dest.upper())}"


def _help(action: argparse.Action, prog: str) -> str:
    """The argument's help with its %-fields filled in, as --help shows it."""
    params = {k: v for k, v in vars(action).items() if v is not argparse.SUPPRESS}
    params["prog"] = prog
    for key, value in params.items():
        if hasattr(value, "__name__"):
            params[key] = value.__name__
    if params.get("choices") is not None:
        params["choices"] = ", ".join(map(str, params["choices"]))
    return (action.help or "") % params


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def _prose(text: str | None, parser: argparse.ArgumentParser) -> list[str]:
    """A description or epilog: kept line for line where the parser keeps it so, else one paragraph."""
    if not text:
        return []
    if issubclass(parser.formatter_class, argparse.RawDescriptionHelpFormatter):
        return ["```text", text.strip("\n"), "```", ""]
    return [" ".join(text.split()), ""]


def _arguments(parser: argparse.ArgumentParser) -> list[str]:
    formatter = parser.formatter_class(prog=parser.prog)
    rows = []
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)) or action.help is argparse.SUPPRESS:
            continue
        meaning = [_help(action, parser.prog)]
        if not meaning[0] and action.default is not None and action.default is not False and action.default != []:
            shown = action.default if isinstance(action.default, (str, int, float)) else " ".join(map(str, action.default))
            meaning = [f"default: {shown}"]
        if action.required and action.option_strings:
            meaning.append("(required)")
        rows.append(f"| `{_cell(_invocation(action, formatter))}` | {_cell(' '.join(m for m in meaning if m))} |")
    if not rows:
        return ["No arguments.", ""]
    return ["| argument | meaning |", "|---|---|", *rows, ""]


def _anchor(title: str) -> str:
    """The anchor GitHub gives a heading."""
    return "".join(c for c in title.lower().replace(" ", "-") if c.isalnum() or c in "-_")


def render() -> str:
    """docs/cli.md as the parsers stand."""
    from lidarnav.cli import build_parser

    parser = build_parser()
    parsers, helps = _subcommands(parser)
    lines = [
        "# The `lidarnav` command",
        "",
        f"<!-- generated from the argparse parsers by {COMMAND} (make docs); do not edit by hand -->",
        "",
        "Every sub-command and its arguments, as `lidarnav COMMAND --help` prints them. "
        "`python -m lidarnav` is the same command.",
        "",
        "| command | what it does |",
        "|---|---|",
        *(f"| [`{name}`](#{_anchor('lidarnav ' + name)}) | {_cell(helps[name] or '')} |" for name in parsers),
        "",
        "Options of `lidarnav` itself:",
        "",
        *_arguments(parser),
    ]
    for name, sub in parsers.items():
        lines += [f"## lidarnav {name}", "", _cell(helps[name] or ""), ""]
        lines += _prose(sub.description, sub) + _arguments(sub) + _prose(sub.epilog, sub)
    return "\n".join(lines).rstrip("\n") + "\n"


def main() -> int:
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(render())
    print(f"wrote {OUT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
