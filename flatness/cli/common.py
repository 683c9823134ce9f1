"""What every command shares: Hydra's entry point on ``flatness/conf/config.yaml`` and one handler
of the errors a user can cause, with the exit codes of the README (2 a bad config or
arguments, 3 bad data, 4 a numerical failure)."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import hydra
from omegaconf import DictConfig

from flatness.data.historian import DataError
from flatness.schema import ConfigError

EXIT_CONFIG, EXIT_DATA, EXIT_NUMERICAL = 2, 3, 4


def error_kind(err: BaseException) -> tuple[str, int]:
    """How a user error is named in a message (``""``: the message says it), and its exit
    code."""
    if isinstance(err, DataError):
        return "", EXIT_DATA
    if isinstance(err, ConfigError):
        return "config error: ", EXIT_CONFIG
    return "", EXIT_CONFIG  # a file argument that is missing or not what it should be


@contextmanager
def user_errors(prog: str, files: bool = False) -> Iterator[None]:
    """The message of an error the user can cause, without a traceback, and its exit code:
    a bad config (:class:`ConfigError`), bad data (:class:`DataError`) and, for commands
    that take a file argument (``files``), a missing or unreadable one (FileNotFoundError,
    ValueError)."""
    kinds: tuple[type[BaseException], ...] = (ConfigError, DataError)
    if files:
        kinds += (FileNotFoundError, ValueError)
    try:
        yield
    except kinds as err:
        prefix, code = error_kind(err)
        print(f"{prog}: {prefix}{err}", file=sys.stderr)
        sys.exit(code)


def hydra_command(task: Callable[[DictConfig], None]) -> Callable[[], None]:
    """``task`` as a Hydra command on ``flatness/conf/config.yaml``, for a console script.

    A config Hydra cannot compose (a typo in an override, an unknown key or group option)
    ends the command with exit code 2, as every other config error does, instead of
    Hydra's 1; a failure inside ``task`` keeps its own code.
    """
    # here, not at the top: flatness-report and flatness-export need no config schemas
    from flatness.cli.config import CONF_PACKAGE, register_configs

    register_configs()
    started = False

    @functools.wraps(task)
    def run(cfg: DictConfig) -> None:
        nonlocal started
        started = True
        task(cfg)

    hydra_main = hydra.main(version_base="1.3", config_path=CONF_PACKAGE, config_name="config")(run)

    @functools.wraps(task)
    def command() -> None:
        try:
            hydra_main()
        except SystemExit as end:
            if end.code == 1 and not started:
                sys.exit(EXIT_CONFIG)
            raise

    return command
