"""The command line's flag types and the configuration's flags: one flag per setting of the Config tree
(``--phase-b.samples 8``), each checked as it is parsed so that bad input gives one line and exit status 2."""

from __future__ import annotations

import argparse


def add_backend_flag(parser) -> None:
    from mjx_ballcup import physics

    parser.add_argument("--backend", choices=list(physics.CHOICES), default=physics.DEFAULT,
                        help="physics: mjx (float32, any JAX device), c (C MuJoCo, float64, host threads) or auto "
                             "(c on the CPU, mjx on an accelerator)")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Defaults shown where there is one (not for required flags, nor argparse's None)."""

    def _get_help_string(self, action):
        if action.required or action.default in (None, argparse.SUPPRESS) or action.default is False:
            return action.help
        return super()._get_help_string(action)


def positive_int(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def nonneg_float(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v >= 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return v


def nonneg_int(text):
    v = whole_number(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


def whole_number(text):
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None


def finite_float(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if v != v or v in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"must be finite, got {text}")
    return v


def strategy_name(text: str) -> str:
    from mjx_ballcup import strategies

    try:
        strategies.config_of(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def none_or_str(text):
    return None if text in ("", "none", "None") else text


def flag_name(path: str) -> str:
    return "--" + path.replace("_", "-")


def add_config_flags(p: argparse.ArgumentParser, only: str = "", skip=()) -> dict:
    """One flag per setting of the Config tree (default None: not given), help showing the default; ``only``: the
    settings under that prefix (``"task."``), less those in ``skip``."""
    import types
    import typing

    from mjx_ballcup import config as config_lib

    flags = {}
    group = p.add_argument_group("configuration (defaults of the default preset; --config/--preset change them)"
                                 if not only else f"{only.rstrip('.')} settings")
    for path, (value, hint) in config_lib.leaves(config_lib.default_config()).items():
        if not path.startswith(only) or path in skip:
            continue
        origin = typing.get_origin(hint)
        kw = {}
        if hint is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif origin is tuple:
            item = typing.get_args(hint)[0]
            kw.update(nargs="+", type=finite_float if item is float else (whole_number if item is int else str),
                      metavar="X" if item is float else ("N" if item is int else "NAME"))
        elif origin in (typing.Union, types.UnionType) and any(typing.get_origin(a) is tuple
                                                                for a in typing.get_args(hint)):
            kw.update(nargs="+", type=finite_float, metavar="X")  # a number or one per axis, or several numbers
        elif origin in (typing.Union, types.UnionType) and float in typing.get_args(hint):
            kw.update(type=finite_float, metavar="X")  # a number, or not set
        elif origin in (typing.Union, types.UnionType):
            kw.update(type=none_or_str, metavar="PATH|none")
        else:
            kw.update(type={int: whole_number, float: finite_float, str: str}[hint],
                      metavar={int: "N", float: "X", str: "NAME"}[hint])
        if path.endswith("strategy.name"):
            from mjx_ballcup import strategies

            names = [n for n in strategies.REGISTRY if n != "evosax"] + ["evosax:ALGORITHM"]
            kw.update(type=strategy_name, metavar="{" + ",".join(names) + "}")
        elif path == "task.backend":
            from mjx_ballcup import physics

            kw.update(choices=list(physics.CHOICES), metavar=None)
        owner = ""
        if ".strategy." in path and not path.endswith(".name"):
            from mjx_ballcup import strategies

            owners = [n for n, m in strategies.REGISTRY.items() if path.rsplit(".", 1)[1] in
                      {f for f in m.Config.__dataclass_fields__}]
            owner = f" [{'/'.join(owners)}]"
        shown = list(value) if isinstance(value, tuple) else value
        dest = "cfg__" + path.replace(".", "__")
        # SUPPRESS: a flag not given leaves no attribute (config_from_args reads only the given ones), and the help
        # shows the config's default once, not argparse's None
        group.add_argument(flag_name(path), dest=dest, default=argparse.SUPPRESS, help=f"default: {shown}{owner}", **kw)
        flags[dest] = path
    return flags
