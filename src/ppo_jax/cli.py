"""`ppo-jax-train`: the command line of `scripts/train.py`.

Every `PPOConfig` field is a flag (underscores become dashes) whose help is the field's
docstring. Flags override the preset, which overrides the defaults. A bad value prints one
line naming the flag and exits with status 2; a failed run exits with 1; a run stopped by
SIGTERM or Ctrl-C saves a checkpoint and exits with 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
import types
import typing
from collections.abc import Sequence
from typing import Any

from ppo_jax.config import PRESETS, PPOConfig, make_config

_START = time.time()


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line (no usage dump) with exit status 2."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _base_type(annotation: Any) -> tuple[Any, bool]:
    """(the non-None type, whether None is allowed) of a resolved field annotation."""
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        non_none = [a for a in args if a is not type(None)]
        return non_none[0], len(non_none) < len(args)
    return annotation, False


def _parse_optional(kind: Any) -> Any:
    def parse(text: str) -> Any:
        if text.lower() in ("none", "null", ""):
            return None
        return kind(text)

    parse.__name__ = getattr(kind, "__name__", "value")
    return parse


def _parse_sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}"
                                         ) from None
    return sizes


_parse_sizes.__name__ = "sizes"


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="ppo-jax-train",
        description="Train PPO (Schulman et al. 2017) on a Brax, MJX or pure-JAX environment.",
        argument_default=argparse.SUPPRESS,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    run = parser.add_argument_group("run")
    run.add_argument("--preset", choices=sorted(PRESETS),
                     help="named settings to start from (flags override them)")
    run.add_argument("--out", help="run folder to write (config.json, metrics.jsonl, "
                     "checkpoints/); default runs/<env>-<seed>")
    run.add_argument("--resume", metavar="OUT",
                     help="continue the run in OUT from its latest checkpoint")
    run.add_argument("--quiet", action="store_true", help="no console output")
    run.add_argument("--verbose", action="store_true", help="full tracebacks on errors")
    run.add_argument("--debug-nans", action="store_true",
                     help="turn on JAX's NaN checking (slow; finds the operation)")
    run.add_argument("--no-tensorboard", action="store_true",
                     help="do not write TensorBoard event files")
    run.add_argument("--max-iterations", type=int,
                     help="stop with a checkpoint after this many iterations of this call")

    fields = parser.add_argument_group("config (PPOConfig fields)")
    hints = typing.get_type_hints(PPOConfig)
    for field in dataclasses.fields(PPOConfig):
        kind, optional = _base_type(hints[field.name])
        help_text = field.metadata.get("help", "")
        default = field.default
        if kind is bool:
            fields.add_argument(_flag(field.name), action=argparse.BooleanOptionalAction,
                                help=f"{help_text} (default: {default})")
            continue
        if typing.get_origin(kind) is tuple:
            parse = _parse_sizes
            shown = ",".join(str(s) for s in default)
        else:
            parse = kind
            shown = default
        if optional:
            parse = _parse_optional(parse)
        fields.add_argument(_flag(field.name), type=parse, metavar=field.name.upper(),
                            help=f"{help_text} (default: {shown})")
    return parser


def _field_of(message: str) -> str | None:
    name = message.split(":", 1)[0].strip()
    names = {f.name for f in dataclasses.fields(PPOConfig)} | {"preset", "out", "resume"}
    return name if name in names else None


def _config_error(message: str) -> str:
    field = _field_of(message)
    if field is None:
        return message
    return f"{_flag(field)}: {message.split(':', 1)[1].strip()}"


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = vars(parser.parse_args(argv))
    verbose = args.pop("verbose", False)
    run_options = {key: args.pop(key) for key in ("out", "resume", "quiet", "debug_nans",
                                                    "no_tensorboard", "max_iterations")
                   if key in args}
    preset = args.pop("preset", None)
    try:
        if "resume" in run_options:
            from ppo_jax import runner

            if preset is not None:
                parser.exit(2, "ppo-jax-train: error: --preset: not allowed with --resume "
                            "(the run's config is saved in its folder)\n")
            saved = runner.load_config(run_options["resume"])
            config = saved.replace(**args) if args else None
        else:
            config = make_config(preset, **args)
    except ValueError as error:
        parser.exit(2, f"ppo-jax-train: error: {_config_error(str(error))}\n")
    except Exception as error:  # a RunError from load_config
        if verbose:
            raise
        parser.exit(getattr(error, "exit_code", 2),
                    f"ppo-jax-train: error: {_config_error(str(error))}\n")

    from ppo_jax import runner

    out = run_options.get("resume") or run_options.get("out")
    if out is None:
        out = os.path.join("runs", f"{config.env.replace('/', '_')}-{config.seed}")
    try:
        result = runner.train_and_log(
            config, out, resume="resume" in run_options, start_time=_START,
            quiet=run_options.get("quiet", False),
            tensorboard=not run_options.get("no_tensorboard", False),
            debug_nans=run_options.get("debug_nans", False),
            max_iterations=run_options.get("max_iterations"))
    except runner.RunError as error:
        if verbose:
            raise
        print(f"ppo-jax-train: error: {_config_error(str(error))}", file=sys.stderr)
        return error.exit_code
    except ValueError as error:
        if verbose:
            raise
        print(f"ppo-jax-train: error: {_config_error(str(error))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ppo-jax-train: interrupted before the first iteration; nothing to resume",
              file=sys.stderr)
        return 130
    del result
    return 0


if __name__ == "__main__":
    sys.exit(main())
