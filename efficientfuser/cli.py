"""The ``efficientfuser`` command: each subcommand is a plain typed function elsewhere.

The parser for a subcommand is built from its function's signature: a parameter without a
default is positional (keyword-only: a required ``--flag``), one with a default is ``--flag``
(underscores become dashes), ``bool`` defaults give ``--flag/--no-flag``, ``list[str]`` takes
several values, and a parameter typed with a dataclass of options gives one ``--flag`` a field,
gathered into it. The function's docstring is the help text. Modules are imported only when their command runs, so
``efficientfuser --help`` stays fast.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import inspect
import sys
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

from efficientfuser.cli_checks import check_flags
from efficientfuser.errors import FILE_ERRORS, USER_ERROR_STATUS, UserError, one_line, os_error_line

# name -> "module:function". A space in the name makes a command group ("data check").
COMMANDS: dict[str, str] = {
    "profile": "efficientfuser.deploy.profile:profile_command",
    "export": "efficientfuser.deploy.export:export_command",
    "bench": "efficientfuser.deploy.bench:bench_command",
    "train": "efficientfuser.train.run:train_command",
    "data check": "efficientfuser.data.commands:check_command",
    "data inspect": "efficientfuser.data.commands:inspect_command",
    "data throughput": "efficientfuser.train.throughput:throughput_command",
    "score": "efficientfuser.eval.commands:score_command",
    "attention": "efficientfuser.eval.attention:attention_command",
    "calibrate-mixing": "efficientfuser.eval.calibrate:calibrate_mixing_command",
    "ablate": "efficientfuser.ablate:ablate_command",
    "carla-eval": "efficientfuser.agents.leaderboard_run:carla_eval_command",
    "b2d-eval": "efficientfuser.agents.b2d_eval:b2d_eval_command",
    "collect": "efficientfuser.sim.commands:collect_command",
    "interventions": "efficientfuser.sim.commands:interventions_command",
    "evaluate": "efficientfuser.sim.commands:evaluate_command",
    "sim render": "efficientfuser.sim.look:render_command",
    "sim towns": "efficientfuser.sim.town_commands:towns_command",
    "sim suites": "efficientfuser.sim.town_commands:suites_command",
    "demo": "efficientfuser.demo:demo_command",
}


def _load(target: str) -> Callable[..., Any]:
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def _add_parameter(parser: argparse.ArgumentParser, param: inspect.Parameter, hint: Any) -> None:
    origin = typing.get_origin(hint)
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        hint = args[0]
        origin = typing.get_origin(hint)
        args = list(typing.get_args(hint))
    flag = "--" + param.name.replace("_", "-")
    required = param.default is inspect.Parameter.empty
    if hint is bool:
        parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=False if required else param.default)
        return
    kind: Any = hint if hint in (int, float, str) else (Path if hint is Path else str)
    nargs = None
    if origin in (list, tuple):
        kind = args[0] if args and args[0] in (int, float, str) else (Path if args and args[0] is Path else str)
        nargs = "+" if required else "*"
    if required and param.kind is inspect.Parameter.KEYWORD_ONLY:  # a required --flag
        parser.add_argument(flag, type=kind, nargs=nargs, required=True, dest=param.name)
    elif required:
        parser.add_argument(param.name, type=kind, nargs=nargs)
    elif nargs is not None and param.default is None:
        # a repeatable list flag: `--set a=1 --set b=2` and `--set a=1 b=2` both give [a=1, b=2]
        parser.add_argument(flag, type=kind, nargs="+", action="extend", default=None, dest=param.name)
    else:
        parser.add_argument(flag, type=kind, nargs=nargs, default=param.default, dest=param.name)


def _options_class(hint: Any) -> Any:
    """The dataclass of a parameter annotated with one (or an Optional of one), else None."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    hint = args[0] if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(args) == 1 else hint
    return hint if dataclasses.is_dataclass(hint) else None


def _options_fields(cls: Any) -> list[inspect.Parameter]:
    """An options dataclass's fields as the keyword parameters they become (``--field``)."""
    out = []
    for f in dataclasses.fields(cls):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        out.append(inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=default))
    return out


def _parser_for(func: Callable[..., Any], sub: argparse.ArgumentParser) -> None:
    hints = typing.get_type_hints(func)
    for param in inspect.signature(func).parameters.values():
        options = _options_class(hints.get(param.name))
        if options is None:
            _add_parameter(sub, param, hints.get(param.name, str))
            continue
        field_hints = typing.get_type_hints(options)
        for field_param in _options_fields(options):
            _add_parameter(sub, field_param, field_hints[field_param.name])


def _call_arguments(func: Callable[..., Any], parsed: dict[str, Any]) -> dict[str, Any]:
    """The parsed flags as ``func``'s arguments: an options dataclass's flags gathered into it."""
    hints = typing.get_type_hints(func)
    kwargs = dict(parsed)
    for param in inspect.signature(func).parameters.values():
        options = _options_class(hints.get(param.name))
        if options is not None:
            kwargs[param.name] = options(**{f.name: kwargs.pop(f.name) for f in dataclasses.fields(options)})
    return kwargs


class _Parser(argparse.ArgumentParser):
    """A parser whose own refusals (``--episodes x``, an unknown flag) are one line too, exit
    status 2, like every other bad input (its subcommands' parsers are of this class too)."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(USER_ERROR_STATUS, f"error: {self.prog}: {message}\n")


def build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, Callable[..., Any] | None]:
    parser = _Parser(prog="efficientfuser", description=__doc__.splitlines()[0])
    # the parser's own names start with "_": a command's flag may be --command (attention's)
    subs = parser.add_subparsers(dest="_command", metavar="COMMAND")
    groups: dict[str, argparse._SubParsersAction] = {}
    chosen: Callable[..., Any] | None = None
    words = [a for a in argv if not a.startswith("-")][:2]
    for name, target in COMMANDS.items():
        group, _, leaf = name.rpartition(" ")
        holder = subs
        if group:
            if group not in groups:
                gp = subs.add_parser(group, help=f"{group} commands")
                groups[group] = gp.add_subparsers(dest="_subcommand", metavar="SUBCOMMAND")
            holder = groups[group]
        wanted = words[: len(name.split(" "))] == name.split(" ")
        if wanted:
            func = _load(target)
            doc = inspect.getdoc(func) or ""
            sub = holder.add_parser(
                leaf,
                help=doc.splitlines()[0] if doc else None,
                description=doc,
                formatter_class=argparse.RawDescriptionHelpFormatter,
            )
            _parser_for(func, sub)
            sub.set_defaults(_func=func, _name=name)
            chosen = func
        else:
            holder.add_parser(leaf, help=f"(see efficientfuser {name} --help)")
    return parser, chosen


# the flags that name a command's output, first found first: what a write error without a
# file name (a full disk) is reported against
OUTPUT_FLAGS = ("out", "plot", "onnx", "lanes", "results")


def _output(command: str, parsed: dict[str, Any]) -> str:
    given = [str(parsed[k]) for k in OUTPUT_FLAGS if parsed.get(k) is not None]
    return f"{given[0]} (the output of {command})" if given else f"efficientfuser {command}"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, _ = build_parser(argv)
    ns = parser.parse_args(argv)
    func = getattr(ns, "_func", None)
    if func is None:
        parser.print_help()
        return 2
    name = ns._name
    parsed = {k: v for k, v in vars(ns).items() if not k.startswith("_")}
    # the one error path: a bad input is one line naming its file or field, exit status 2; any
    # other exception is a bug and keeps its traceback
    try:
        # every flag within its range (cli_checks.py), before anything is made or written
        check_flags(name, parsed)
        # an options dataclass validates its flags as it is built
        kwargs = _call_arguments(func, parsed)
        result = func(**kwargs)
    except (UserError, *FILE_ERRORS) as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return USER_ERROR_STATUS
    except OSError as exc:  # a full disk, a file-size limit: one line naming the file or the output
        line = os_error_line(exc, _output(name, parsed))
        if line is None:
            raise
        print(f"error: {line}", file=sys.stderr)
        return USER_ERROR_STATUS
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(result) if isinstance(result, int) and not isinstance(result, bool) else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
