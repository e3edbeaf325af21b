"""socnav as a Gymnasium environment (the ``gym`` extra: ``pip install -e '.[gym]'``).

Importing this module registers ``socnav/Navigate-v0`` (:class:`services.gym.env.NavigateEnv`), as
Gymnasium's third-party environments do; ``gymnasium.make("services.gym:socnav/Navigate-v0")``
imports it for you::

    import gymnasium
    import services.gym  # noqa: F401  registers socnav/Navigate-v0

    env = gymnasium.make("socnav/Navigate-v0", family="circle-crossing", humans=5)
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

ENV_ID = "socnav/Navigate-v0"


def register_envs() -> None:
    """Register :data:`ENV_ID` once (also the ``gymnasium.envs`` entry point of older Gymnasium)."""
    if ENV_ID not in registry:
        register(id=ENV_ID, entry_point="services.gym.env:NavigateEnv")


register_envs()
