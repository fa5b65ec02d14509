"""gentlegrasp: tactile-driven gentle grasping and human-to-robot handover (Ford et al.)."""

__version__ = "0.1.0"


class ConfigError(ValueError):
    """A bad setting of a process or a model: the message names the setting and what to fix.

    Process shells catch it, print the one line and exit with code 2."""


def _install_run_clock() -> None:
    """A process of a simulated run slower than real time keeps its run's clock (comms/clock.py) from
    its first import of gentlegrasp, before any of its code reads the time."""
    from gentlegrasp.comms import clock

    clock.install_from_env()


_install_run_clock()
