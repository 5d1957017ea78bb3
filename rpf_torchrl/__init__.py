"""rpf_torchrl: ensemble randomized-prior-function Q-learning for intersections, in TorchRL.

Hoel, Tram and Sjöberg, "Reinforcement Learning with Uncertainty Estimation for
Tactical Decision-Making in Intersections", ITSC 2020.

Importing the package registers the gymnasium environment ``"rpf_torchrl/Intersection-v0"``
(an entry-point string: nothing heavy is imported until ``gymnasium.make``).
"""

__version__ = "0.1.0"


def _register_gym() -> None:
    try:
        import gymnasium as gym
    except ImportError:  # gymnasium is optional for the package itself
        return
    if "rpf_torchrl/Intersection-v0" not in gym.registry:
        gym.register(id="rpf_torchrl/Intersection-v0", entry_point="rpf_torchrl.envs.gym_wrapper:IntersectionGymEnv")


_register_gym()
