"""The entry point of every recipe: Hydra's ``main`` with the user's mistakes reported in one line.

A recipe that stops on a :class:`~nsactor.envs.data.storage.DatasetError`, a
:class:`~nsactor.agents.checkpoint.CheckpointError`, a ``ValueError`` (a bad config value, refused while the
recipe builds from its config) or a ``FileNotFoundError`` (a path in the config that is not there) prints
``error: <message>`` to stderr and exits 1, where Hydra would print a traceback around the message.
``NSACTOR_TRACEBACK=1`` shows the full traceback instead. Other exceptions are bugs and keep Hydra's report.

    @recipe_main("bc_multitask")           # recipes/bc_multitask.yaml, beside the recipe
    def main(cfg: DictConfig) -> None: ...
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable

import hydra
from nsactor.agents.checkpoint import CheckpointError
from nsactor.envs.data.storage import DatasetError
from omegaconf import DictConfig

# what a user can mend from the message alone: a dataset, a checkpoint, a config value or a path it names
USER_ERRORS = (DatasetError, CheckpointError, ValueError, FileNotFoundError)
TRACEBACK_ENV = "NSACTOR_TRACEBACK"


def one_line(err: BaseException) -> str:
    """``error: <message>`` on one line (a message's own line breaks become spaces)."""
    message = " ".join(line.strip() for line in str(err).splitlines() if line.strip())
    return f"error: {message or type(err).__name__}"


def report_user_errors(fn: Callable[[DictConfig], object]) -> Callable[[DictConfig], object]:
    """``fn`` with :data:`USER_ERRORS` turned into :func:`one_line` on stderr and exit status 1."""

    @functools.wraps(fn)  # Hydra unwraps ``__wrapped__`` to find the recipe's file, so config_path stays its folder
    def task(cfg: DictConfig):
        try:
            return fn(cfg)
        except USER_ERRORS as err:
            if os.environ.get(TRACEBACK_ENV) == "1":
                raise
            print(one_line(err), file=sys.stderr, flush=True)
            raise SystemExit(1) from None

    return task


def recipe_main(config_name: str) -> Callable:
    """``hydra.main`` on ``<config_name>.yaml`` beside the recipe, with :func:`report_user_errors`."""

    def decorate(fn):
        return hydra.main(config_path=".", config_name=config_name, version_base="1.3")(report_user_errors(fn))

    return decorate
