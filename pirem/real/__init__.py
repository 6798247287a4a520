"""The real system behind an interface (:class:`pirem.episode.System`): what ``--real`` names.

==================================  ============================================================
``--real`` (or the task file's       the system
``[real] system``)
==================================  ============================================================
``mjcf`` (default for an MJCF)      the plant's own MJCF, stepped by MuJoCo (:class:`pirem.plant.Simulation`)
``gymnasium:ID``                    a Gymnasium environment, ``gymnasium.make(ID, **make)``
``MODULE:FACTORY``                  ``MODULE.FACTORY(**make)``: a Gymnasium environment of your own
``driver:COMMAND``                  a driver process speaking the line protocol on its stdin/stdout
``tcp:HOST:PORT``                   a driver speaking it on a local socket (:mod:`pirem.real.driver`)
==================================  ============================================================

A Gymnasium environment needs a state map (the task file's ``[real.state]``: one expression of
the observation ``obs`` per state coordinate, :mod:`pirem.real.expr`) and may be placed at the
start state (``[real.place]``); see :mod:`pirem.real.gym`.
"""
from __future__ import annotations

import shlex

from pirem.errors import UserError

KINDS = ("mjcf", "gymnasium:ID", "MODULE:FACTORY", "driver:COMMAND", "tcp:HOST:PORT")


def spec_for(plant, given: str | None) -> str:
    """The system a run uses: ``given`` (``--real``), else the task file's ``[real] system``, else
    the plant's MJCF; a task file with neither is a UserError."""
    if given:
        return given
    if plant.model is not None:
        return "mjcf"
    from pirem import taskfile

    spec = taskfile.real_table(plant.path).get("system")
    if not spec:
        raise UserError(f"{plant.path}: a task file has no system of its own; pass --real "
                        f"({' | '.join(KINDS[1:])}) or add system = \"gymnasium:Pendulum-v1\" under [real]")
    return str(spec)


def open_system(plant, spec: str, seed: int):
    """The real system ``spec`` names, for ``plant``'s task; bad input is a UserError (one line)."""
    from pirem import plant as plants

    kind, _, rest = spec.partition(":")
    if spec == "mjcf":
        if plant.model is None:
            raise UserError(f"--real mjcf: {plant.path} is a task file, with no MJCF to step; pass one of "
                            f"{', '.join(KINDS[1:])}")
        return plants.Simulation(plant)
    if kind == "driver":
        from pirem.real import driver

        if not rest.strip():
            raise UserError("--real driver:COMMAND: the command is empty, e.g. "
                            "driver:'python -m pirem.drivers.mjcf models/cartpole_spring.xml'")
        return driver.Driver.start(shlex.split(rest), plant, spec)
    if kind == "tcp":
        from pirem.real import driver

        return driver.Driver.connect(rest, plant, spec)
    if rest:
        from pirem.real import gym

        return gym.GymSystem.make(plant, kind, rest, seed, spec)
    raise UserError(f"--real {spec}: not a system; use one of {', '.join(KINDS)}")


def close(system) -> None:
    """End the session with a system (a driver's connection); nothing for the others."""
    if hasattr(system, "close"):
        system.close()
