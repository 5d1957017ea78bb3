"""rpf_torchrl: ensemble randomized-prior-function Q-learning for intersections, in TorchRL.

Hoel, Tram and Sjöberg, "Reinforcement Learning with Uncertainty Estimation for
Tactical Decision-Making in Intersections", ITSC 2020.
"""

__version__ = "0.1.0"
