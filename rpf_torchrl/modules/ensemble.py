"""Ensemble Q-network with randomized prior functions (Hoel, Tram, Sjöberg 2020, Sect. II-B, III-E).

Member ``k`` computes ``Q_k(s, ·) = f(s; θ_k) + β · p(s; θ̂_k)`` where ``f`` is trainable and ``p``
(the *prior*) has the same architecture (or, with ``prior_joint_hidden``, another joint width), is
randomly initialised and then frozen. All ``K`` members
are evaluated together from stacked weights ``[K, in, out]`` with :func:`torch.baddbmm` — there is no
Python loop over members.

Architecture (paper Sect. III-E, Fig. 4), per member:

* each of the 4 vehicle slots (6 features) goes through the *same* dense layers 6→32→16 (ReLU) —
  equivalent to the paper's 1-D convolutions (32 filters of size/stride 6, then 16 filters of size 1);
* the ego features (3) go through a dense layer 3→16 (ReLU);
* ``[ego, slot1, slot2, slot3, slot4]`` are concatenated **in slot order** (16·5 = 80; no pooling,
  because action "follow car j" refers to slot j), then a joint dense layer 80→64 (ReLU);
* a linear dueling head: ``Q = V + (A − mean_a A)`` (mean over all actions, per sample).

Two explicit modes of :meth:`EnsembleQNetwork.forward` (never guessed from a shape):

* acting, ``member_aligned=False``: ``observation [*B, 27] → [*B, K, A]``, every member on the same state;
* training, ``member_aligned=True``: ``observation [K, *M, 27] → [K, *M, A]``, row ``k`` through member
  ``k`` only.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

__all__ = [
    "INITS",
    "LAYER_INITS",
    "keras_fans",
    "keras_glorot_normal_std",
    "keras_glorot_uniform_limit",
    "slice_members",
    "EnsembleLinear",
    "EnsembleQNetwork",
    "EnsembleQNetworkMode",
    "make_ensemble_value_module",
]

from rpf_torchrl.layout import EGO_DIM, N_ACTIONS, SLOT_DIM  # noqa: E402  (the paper's layout, one place)
from rpf_torchrl.layout import MAX_VEHICLES as N_SLOTS  # noqa: E402

#: network-level weight initialisations of :class:`EnsembleQNetwork` (see its docstring)
INITS = ("keras", "torch", "xavier_normal")
#: layer-level weight initialisations of :class:`EnsembleLinear` (see its docstring); the network's
#: ``"keras"`` maps to ``glorot_normal`` on hidden layers and ``glorot_uniform`` on the output layer
LAYER_INITS = ("torch", "xavier_normal", "glorot_normal", "glorot_uniform")
#: Keras 2.3.1's ``VarianceScaling`` divides the truncated normal's std by this (the std of a unit
#: normal truncated at ±2), so that the truncated draw has the intended std
KERAS_TRUNCATION_CORRECTION = 0.87962566103423978


def keras_fans(in_features: int, out_features: int, receptive_field: int = 1) -> tuple[int, int]:
    """Keras' ``_compute_fans`` for a layer seen as ``Dense`` (``receptive_field=1``) or as a ``Conv1D``
    of kernel size ``receptive_field`` over ``in_features / receptive_field`` input channels with
    ``out_features`` filters: ``fan_in = in_channels · rf = in_features``, ``fan_out = filters · rf``.

    >>> keras_fans(6, 32, receptive_field=6)  # the first slot layer: Conv1D(32, kernel 6, stride 6)
    (6, 192)
    >>> keras_fans(80, 64)
    (80, 64)
    """
    if in_features % receptive_field:
        raise ValueError(f"in_features={in_features} is not a multiple of receptive_field={receptive_field}")
    return in_features, out_features * receptive_field


def keras_glorot_normal_std(fan_in: int, fan_out: int) -> tuple[float, float]:
    """Keras 2.3.1 ``glorot_normal``: ``(std, bound)`` of the draw — the normal's std before truncation,
    ``√(2/(fan_in+fan_out)) / 0.8796…``, and the truncation bound ``±2·std``; the truncated draw's own
    std is then ``√(2/(fan_in+fan_out))``."""
    std = math.sqrt(2.0 / (fan_in + fan_out)) / KERAS_TRUNCATION_CORRECTION
    return std, 2.0 * std


def keras_glorot_uniform_limit(fan_in: int, fan_out: int) -> float:
    """Keras' ``glorot_uniform`` (its ``Dense`` default): ``U(-limit, limit)``, ``limit = √(6/(fan_in+fan_out))``."""
    return math.sqrt(6.0 / (fan_in + fan_out))


def _check_positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


class EnsembleLinear(nn.Module):
    """``K`` independent linear layers evaluated in one :func:`torch.baddbmm`.

    ``weight`` is ``[K, in, out]`` and ``bias`` is ``[K, 1, out]``; each member is initialised
    independently from the global torch RNG, by ``init``:

    * ``"torch"``: like :class:`torch.nn.Linear` (``U(-1/√in, 1/√in)`` for weight and bias);
    * ``"xavier_normal"``: an untruncated normal of std ``√(2/(in+out))`` with the layer's dense fans,
      zero biases (``torch.nn.init.xavier_normal_``; the project's default before round 3, *not* what the
      authors' Keras code gives);
    * ``"glorot_normal"``: Keras 2.3.1's ``glorot_normal`` — a normal of std ``√(2/(fan_in+fan_out))/0.8796``
      truncated at ±2 of that std (:func:`keras_glorot_normal_std`), zero biases;
    * ``"glorot_uniform"``: Keras' ``glorot_uniform`` (the default of a Keras ``Dense`` that sets no
      initializer), ``U(±√(6/(fan_in+fan_out)))``, zero biases.

    For the two Keras inits the fans are Keras': ``receptive_field > 1`` makes the layer count as a
    ``Conv1D`` of that kernel size (:func:`keras_fans`: ``fan_out = out · receptive_field``).

    With ``frozen=True`` the weights are registered as *buffers* (not parameters): they are saved in
    ``state_dict`` and moved by ``.to()``, but never returned by ``parameters()`` and so never reach an
    optimiser. This is how the randomized prior functions are stored.

    Input ``x_KNI`` ``[K, N, in]`` → output ``[K, N, out]``.

    >>> layer = EnsembleLinear(3, 5, 2)
    >>> layer(torch.zeros(3, 7, 5)).shape
    torch.Size([3, 7, 2])
    >>> len(list(EnsembleLinear(3, 5, 2, frozen=True).parameters()))
    0
    """

    def __init__(
        self,
        num_members: int,
        in_features: int,
        out_features: int,
        *,
        frozen: bool = False,
        init: str = "torch",
        receptive_field: int = 1,
        device=None,
        dtype=None,
    ) -> None:
        super().__init__()
        if init not in LAYER_INITS:
            raise ValueError(f"init must be one of {LAYER_INITS}, got {init!r}")
        self.num_members = _check_positive_int("num_members", num_members)
        self.in_features = _check_positive_int("in_features", in_features)
        self.out_features = _check_positive_int("out_features", out_features)
        _check_positive_int("receptive_field", receptive_field)
        fan_in, fan_out = keras_fans(in_features, out_features, receptive_field)
        self.init = init
        self.frozen = bool(frozen)
        factory = {"device": device, "dtype": dtype}
        weight = torch.empty(num_members, in_features, out_features, **factory)
        bias = torch.empty(num_members, 1, out_features, **factory)
        with torch.no_grad():
            if init == "torch":
                bound = 1.0 / math.sqrt(in_features)
                weight.uniform_(-bound, bound)
                bias.uniform_(-bound, bound)
            else:
                if init == "xavier_normal":  # untruncated, dense fans
                    weight.normal_(0.0, math.sqrt(2.0 / (in_features + out_features)))
                elif init == "glorot_normal":  # Keras 2.3.1: truncated at ±2 std, std corrected
                    std, bound = keras_glorot_normal_std(fan_in, fan_out)
                    nn.init.trunc_normal_(weight, 0.0, std, -bound, bound)
                else:  # glorot_uniform
                    limit = keras_glorot_uniform_limit(fan_in, fan_out)
                    weight.uniform_(-limit, limit)
                bias.zero_()
        if self.frozen:
            self.register_buffer("weight", weight)
            self.register_buffer("bias", bias)
        else:
            self.weight = nn.Parameter(weight)
            self.bias = nn.Parameter(bias)

    def forward(self, x_KNI: Tensor) -> Tensor:
        if x_KNI.dim() != 3 or x_KNI.shape[0] != self.num_members:
            raise ValueError(
                f"EnsembleLinear expects input [K={self.num_members}, N, {self.in_features}], "
                f"got {tuple(x_KNI.shape)}"
            )
        return torch.baddbmm(self.bias, x_KNI, self.weight)

    def extra_repr(self) -> str:
        return (
            f"num_members={self.num_members}, in_features={self.in_features}, "
            f"out_features={self.out_features}, frozen={self.frozen}"
        )


def _layer_inits(init: str) -> tuple[str, str]:
    """The network-level ``init`` as ``(hidden layers' init, output layer's init)`` of :class:`EnsembleLinear`:
    ``"keras"`` is the authors' file (``glorot_normal`` set on every conv and hidden dense layer, the
    output Dense left at Keras' default ``glorot_uniform``); ``"torch"`` and ``"xavier_normal"`` are one
    init for every layer."""
    if init == "keras":
        return "glorot_normal", "glorot_uniform"
    if init in ("torch", "xavier_normal"):
        return init, init
    raise ValueError(f"init must be one of {INITS}, got {init!r}")


def _dueling_matrix(n_actions: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``C [1 + A, A]`` with ``[V, A_1..A_A] @ C = V + A − mean_a A`` (cached per dtype/device)."""
    key = (n_actions, dtype, device)
    c = _DUELING_MATRICES.get(key)
    if c is None:
        c = torch.full((1 + n_actions, n_actions), -1.0 / n_actions, dtype=torch.float64)
        c[0] = 1.0
        c[1:] += torch.eye(n_actions, dtype=torch.float64)
        c = _DUELING_MATRICES[key] = c.to(device=device, dtype=dtype)
    return c


_DUELING_MATRICES: dict = {}


class _TrunkBase(nn.Module):
    """One network (``f`` or ``p``) for all K members; subclasses give the layers and the computation.

    :meth:`functional` runs the computation from given weight tensors (in :meth:`weights` order),
    which lets the loss evaluate the target ``f`` and the prior straight from its parameter containers,
    without swapping parameters into the module. :meth:`forward` does the same with the layers' own
    weights, or calls the :class:`EnsembleLinear` modules when a forward hook is registered (so hooks
    work).
    """

    n_actions: int
    dueling: bool
    #: S agents of ``K = G / S`` members each (set by :class:`EnsembleQNetwork`); see :meth:`_run_agents`
    population_size: int = 1

    def layers(self) -> list[EnsembleLinear]:
        raise NotImplementedError

    def _layer_names(self) -> list[str]:
        raise NotImplementedError

    def weight_names(self) -> list[str]:
        """Names (relative to this trunk) of the tensors returned by :meth:`weights`, in order."""
        return [f"{n}.{t}" for n in self._layer_names() for t in ("weight", "bias")]

    def weights(self) -> list[Tensor]:
        """``[weight, bias]`` of every layer of :meth:`layers`, flattened in that order."""
        return [t for layer in self.layers() for t in (layer.weight, layer.bias)]

    def forward(self, obs_KNO: Tensor) -> Tensor:
        layers = self.layers()
        K = layers[0].num_members
        if obs_KNO.dim() != 3 or obs_KNO.shape[0] != K:
            raise ValueError(f"trunk expects input [K={K}, N, in], got {tuple(obs_KNO.shape)}")
        if _have_forward_hooks(layers):
            # through the modules, so that their hooks run (and see outputs that are not modified later);
            # one pass for all agents, not per agent as in _run_agents
            return self._run(obs_KNO, layers, inplace=False)
        return self._run_agents(obs_KNO, [layer.weight for layer in layers], [layer.bias for layer in layers])

    def functional(self, weights: Sequence[Tensor], obs_GNO: Tensor) -> Tensor:
        """Same as :meth:`forward` with the given ``weights`` (:meth:`weights` order, each ``[G, ...]``).

        ``G`` is the leading dim of every weight and of ``obs_GNO`` ``[G, N, O]``; row ``g`` goes
        through member ``g`` of the weights only. No shape checks (the caller's job), no module hooks.

        >>> trunk = EnsembleQNetwork(num_members=2).f
        >>> x = torch.rand(2, 5, 27)
        >>> torch.equal(trunk.functional(trunk.weights(), x), trunk(x))
        True
        """
        return self._run_agents(obs_GNO, list(weights[0::2]), list(weights[1::2]))

    def _run_agents(self, obs_GNO: Tensor, weight: list[Tensor], bias: list[Tensor]) -> Tensor:
        """:meth:`_run` of all ``G = S K`` members, each agent's result bit for bit what it gets alone.

        A matmul's result may depend on where its operands start in memory: on an AVX2 CPU here,
        ``baddbmm``'s members whose output started off a 16-byte boundary differed in the last bit from
        the same member's in a fresh tensor, and so did gradients computed from a misaligned slice of an
        upstream gradient (``tests/modules/test_ensemble_qnetwork.py``). A fresh tensor starts on a 64-byte
        boundary (torch's CPU allocator). So all agents go through one batched pass only when every
        agent's block of every activation, weight and gradient of the pass is a multiple of 64 bytes
        (in float32 ``K N`` a multiple of 16, and ``K · in · out`` of every layer), as in the update's
        ``[K, 32]`` batch. Otherwise (acting on one state per agent) each agent's pass runs alone on its
        slices of the input and weights (copied to fresh tensors where they start off a 64-byte boundary),
        the gradient of its output likewise copied before its backward, and the outputs are concatenated.
        """
        S = self.population_size
        G, N, _ = obs_GNO.shape
        K = G // S
        m = max(1, 64 // obs_GNO.element_size())  # elements per 64 bytes (16 in float32)
        if S == 1 or ((K * N) % m == 0 and all((K * w.shape[1] * w.shape[2]) % m == 0 for w in weight)):
            return self._run(obs_GNO, [_BoundLinear(w, b) for w, b in zip(weight, bias)], inplace=True)
        outs = []
        for s in range(S):
            rows = slice(s * K, (s + 1) * K)
            linears = [_BoundLinear(_aligned(w[rows]), _aligned(b[rows])) for w, b in zip(weight, bias)]
            out = self._run(_aligned(obs_GNO[rows]), linears, inplace=True)
            outs.append(_AlignedGrad.apply(out) if out.requires_grad else out)
        return torch.cat(outs)

    def _head(self, out_KNH: Tensor) -> Tensor:
        if not self.dueling:
            return out_KNH
        # V + A − mean_a A as one matmul with a constant [1+A, A] matrix (fewer ops than slicing).
        return torch.matmul(out_KNH, _dueling_matrix(self.n_actions, out_KNH.dtype, out_KNH.device))


class _EnsembleTrunk(_TrunkBase):
    """The paper's network (Fig. 4) for all K members: slot layers, ego layer, joint layer, head."""

    def __init__(
        self,
        *,
        num_members: int,
        n_actions: int,
        ego_dim: int,
        n_slots: int,
        slot_dim: int,
        slot_hidden: Sequence[int],
        ego_hidden: int,
        joint_hidden: int,
        dueling: bool,
        frozen: bool,
        init: str,
    ) -> None:
        super().__init__()
        K = num_members
        self.n_actions = n_actions
        self.ego_dim = ego_dim
        self.n_slots = n_slots
        self.slot_dim = slot_dim
        self.dueling = dueling
        hidden_init, head_init = _layer_inits(init)
        slot_layers = []
        width = slot_dim
        for i, h in enumerate(slot_hidden):
            # The authors' first slot layer is a Conv1D of kernel = stride = slot_dim over one channel (the
            # others' features as a sequence), the next ones Conv1Ds of kernel 1: Keras counts the first's
            # fans with its receptive field (fan_out = h · slot_dim).
            slot_layers.append(EnsembleLinear(K, width, h, frozen=frozen, init=hidden_init,
                                              receptive_field=slot_dim if i == 0 else 1))
            width = h
        self.slot_layers = nn.ModuleList(slot_layers)
        self.ego_layer = EnsembleLinear(K, ego_dim, ego_hidden, frozen=frozen, init=hidden_init)
        self.joint_layer = EnsembleLinear(K, ego_hidden + n_slots * width, joint_hidden, frozen=frozen,
                                          init=hidden_init)
        # One head matmul: column 0 is V(s) (dueling), the remaining n_actions columns are A(s, ·).
        self.head = EnsembleLinear(K, joint_hidden, n_actions + int(dueling), frozen=frozen, init=head_init)

    def layers(self) -> list[EnsembleLinear]:
        """The layers in evaluation order: slot layers, ego layer, joint layer, head."""
        return [*self.slot_layers, self.ego_layer, self.joint_layer, self.head]

    def _layer_names(self) -> list[str]:
        return [f"slot_layers.{i}" for i in range(len(self.slot_layers))] + ["ego_layer", "joint_layer", "head"]

    def _run(self, obs_KNO: Tensor, linears, *, inplace: bool) -> Tensor:
        K, N, _ = obs_KNO.shape
        # In-place ReLU on fresh matmul outputs is autograd-safe (baddbmm's backward does not need its
        # output) and saves an allocation per layer; not when module hooks may hold those outputs.
        relu = torch.relu_ if inplace else torch.relu
        *slot_linears, ego_linear, joint_linear, head_linear = linears
        ego_KNE = obs_KNO[..., : self.ego_dim]
        # [K, N, n_slots*slot_dim] -> [K, N*n_slots, slot_dim]: every slot through the same weights.
        slots_KSD = obs_KNO[..., self.ego_dim :].reshape(K, N * self.n_slots, self.slot_dim)
        for linear in slot_linears:
            slots_KSD = relu(linear(slots_KSD))
        # Back to [K, N, n_slots*hidden] (a view), slot order preserved (slot1 features first).
        slots_KNH = slots_KSD.view(K, N, -1)
        ego_KNH = relu(ego_linear(ego_KNE))
        joint_KNH = relu(joint_linear(torch.cat([ego_KNH, slots_KNH], dim=-1)))
        return self._head(head_linear(joint_KNH))


class _EnsembleMLPTrunk(_TrunkBase):
    """A plain MLP for all K members (any observation size): ``obs_dim → num_cells… → head`` (ReLU)."""

    def __init__(self, *, num_members: int, n_actions: int, obs_dim: int, num_cells: Sequence[int],
                 dueling: bool, frozen: bool, init: str) -> None:
        super().__init__()
        self.n_actions = n_actions
        self.dueling = dueling
        widths = [obs_dim, *num_cells]
        hidden_init, head_init = _layer_inits(init)
        self.hidden = nn.ModuleList(
            EnsembleLinear(num_members, a, b, frozen=frozen, init=hidden_init)
            for a, b in zip(widths[:-1], widths[1:])
        )
        self.head = EnsembleLinear(num_members, widths[-1], n_actions + int(dueling), frozen=frozen, init=head_init)

    def layers(self) -> list[EnsembleLinear]:
        """The layers in evaluation order: hidden layers, head."""
        return [*self.hidden, self.head]

    def _layer_names(self) -> list[str]:
        return [f"hidden.{i}" for i in range(len(self.hidden))] + ["head"]

    def _run(self, obs_KNO: Tensor, linears, *, inplace: bool) -> Tensor:
        relu = torch.relu_ if inplace else torch.relu
        *hidden, head = linears
        x = obs_KNO
        for linear in hidden:
            x = relu(linear(x))
        return self._head(head(x))


def _padded_rows(num_members: int, rows: int, element_size: int = 4) -> int:
    """The least ``n' ≥ rows`` with ``num_members · n' · element_size`` a multiple of 64 bytes.

    >>> _padded_rows(10, 1), _padded_rows(10, 8), _padded_rows(1, 1), _padded_rows(10, 100)
    (8, 8, 16, 104)
    """
    per_64 = max(1, 64 // element_size)  # elements per 64 bytes
    q = per_64 // math.gcd(num_members, per_64)
    return -(-rows // q) * q


def _have_forward_hooks(modules: Sequence[nn.Module]) -> bool:
    from torch.nn.modules import module as _module

    if _module._global_forward_hooks or _module._global_forward_pre_hooks:
        return True
    return any(m._forward_hooks or m._forward_pre_hooks for m in modules)


def _aligned(t: Tensor) -> Tensor:
    """``t``, or a fresh copy of it when its data starts off a 64-byte boundary (a fresh tensor's)."""
    return t if t.data_ptr() % 64 == 0 else t.clone(memory_format=torch.contiguous_format)


class _AlignedGrad(torch.autograd.Function):
    """Identity whose backward hands on the incoming gradient as :func:`_aligned` of it."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g: Tensor) -> Tensor:
        return _aligned(g)


class _BoundLinear:
    """``x ↦ baddbmm(bias, x, weight)`` for given tensors (the functional twin of EnsembleLinear)."""

    __slots__ = ("weight", "bias")

    def __init__(self, weight: Tensor, bias: Tensor) -> None:
        self.weight, self.bias = weight, bias

    def __call__(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleQNetwork(nn.Module):
    """K-member ensemble Q-network with randomized prior functions, all members batched.

    ``Q_k(s, ·) = f(s; θ_k) + prior_scale · p(s; θ̂_k)``. ``f``'s weights are parameters
    (``net.f``); ``p``'s weights are frozen buffers (``net.prior``): in ``state_dict`` (checkpoints
    and target-network copies carry them), never in ``parameters()``, never updated. The prior is part
    of every output (acting and targets alike). With ``prior_scale == 0`` no prior is built at all
    (``net.prior is None``); ``num_members=1, prior_scale=0`` is the plain DQN network.

    Args (keyword-only; defaults are the paper's):
        num_members: K (Table II: 10).
        prior_scale: β (Table II: 1), ``>= 0``.
        n_actions: number of learned actions (6; the fallback is not a learned action).
        ego_dim, n_slots, slot_dim: observation layout ``ego_dim + n_slots * slot_dim`` (3 + 4·6 = 27).
        slot_hidden: widths of the shared per-vehicle layers ((32, 16), the paper's two 1-D convs).
        ego_hidden: width of the ego dense layer (16).
        joint_hidden: width of the joint dense layer (64).
        prior_joint_hidden: width of the prior's joint dense layer; ``None`` (the default, as the
            authors' code builds it) is ``joint_hidden``. Another value changes the trainable network's
            width and leaves the prior's (or the reverse); the outputs have the same shape either way.
        dueling: dueling head ``V + (A − mean_a A)`` (True).
        init: for ``f`` and the prior alike (see :class:`EnsembleLinear`):

            * ``"torch"`` (the default): ``nn.Linear``'s on every layer, U(±1/√fan_in) weights and biases —
              the init that passes issue 30's calibration check at 1M (the authors' does not; README
              Assumptions);
            * ``"keras"``: what the authors' Keras 2.3.1 code gives
              (carljohanhoel/BayesianRLForAutonomousDriving ``src/network_architecture.py``) —
              ``glorot_normal`` (truncated at ±2σ, std corrected by 0.8796) on the slot, ego and joint
              layers, with Keras' fans (the first slot layer is a ``Conv1D`` of kernel 6: fan_in 6,
              fan_out 192), Keras' default ``glorot_uniform`` on the output (dueling) layer, zero biases;
            * ``"xavier_normal"``: untruncated Glorot-normal with dense fans on every layer, zero biases —
              the default before round 3, whose prior is ~2.3× wider than the authors'.
        num_cells, obs_dim: a plain ensemble MLP instead of the slot network — ``obs_dim`` inputs, hidden
            widths ``num_cells`` (TorchRL's ``MLP`` convention), ReLU, the same head; for any TorchRL task
            (e.g. ``obs_dim=4, n_actions=2, num_cells=[64, 64]`` for CartPole). The prior has the same
            architecture either way.
        population_size: S independent agents of K members each in one network (population training;
            default 1). Agent ``s`` owns members ``[s K, (s+1) K)``; build one from single-agent networks
            with :meth:`stack`, take one out with :meth:`agent`.

    Forward:
        ``forward(observation, *, member_aligned=False)``

        * ``member_aligned=False`` (acting): ``observation [*B, 27]`` → ``q_BKA [*B, K, n_actions]``;
          with a population the ``B`` rows are S contiguous groups, group ``s`` through agent ``s``'s
          K members;
        * ``member_aligned=True`` (training): ``observation [S K, *M, 27]`` → ``q_KMA [S K, *M, n_actions]``,
          row ``k`` through member ``k`` only (``ValueError`` if the leading dim is not ``K``).

    >>> net = EnsembleQNetwork(num_members=10)
    >>> net(torch.zeros(27)).shape
    torch.Size([10, 6])
    >>> net(torch.zeros(5, 27)).shape
    torch.Size([5, 10, 6])
    >>> net(torch.zeros(10, 32, 27), member_aligned=True).shape
    torch.Size([10, 32, 6])
    >>> sum(p.numel() for p in net.parameters()) == sum(b.numel() for b in net.prior.buffers())
    True
    """

    def __init__(
        self,
        *,
        num_members: int = 10,
        prior_scale: float = 1.0,
        n_actions: int = N_ACTIONS,
        ego_dim: int = EGO_DIM,
        n_slots: int = N_SLOTS,
        slot_dim: int = SLOT_DIM,
        slot_hidden: Sequence[int] = (32, 16),
        ego_hidden: int = 16,
        joint_hidden: int = 64,
        prior_joint_hidden: int | None = None,
        dueling: bool = True,
        init: str = "torch",
        population_size: int = 1,
        num_cells: Sequence[int] | None = None,
        obs_dim: int | None = None,
    ) -> None:
        super().__init__()
        _check_positive_int("num_members", num_members)
        _check_positive_int("population_size", population_size)
        _check_positive_int("n_actions", n_actions)
        _check_positive_int("ego_dim", ego_dim)
        _check_positive_int("n_slots", n_slots)
        _check_positive_int("slot_dim", slot_dim)
        _check_positive_int("ego_hidden", ego_hidden)
        _check_positive_int("joint_hidden", joint_hidden)
        if prior_joint_hidden is not None:
            _check_positive_int("prior_joint_hidden", prior_joint_hidden)
            if num_cells is not None:
                raise ValueError("prior_joint_hidden is a width of the slot network's joint layer; a plain MLP "
                                 "(num_cells=[...]) has none")
        if init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {init!r}")
        slot_hidden = tuple(slot_hidden)
        if len(slot_hidden) == 0:
            raise ValueError(f"slot_hidden must have at least one layer, got {slot_hidden!r}")
        for i, h in enumerate(slot_hidden):
            _check_positive_int(f"slot_hidden[{i}]", h)
        try:
            prior_scale = float(prior_scale)
        except (TypeError, ValueError):
            raise ValueError(f"prior_scale must be a float >= 0, got {prior_scale!r}") from None
        if not (prior_scale >= 0.0 and math.isfinite(prior_scale)):
            raise ValueError(f"prior_scale must be a finite float >= 0, got {prior_scale!r}")

        self.num_members = num_members
        self.population_size = population_size
        self.total_members = num_members * population_size
        self.prior_scale = prior_scale
        self.n_actions = n_actions
        self.dueling = bool(dueling)
        self.init = init
        if num_cells is None:  # the paper's slot network
            if obs_dim is not None and obs_dim != ego_dim + n_slots * slot_dim:
                raise ValueError(f"obs_dim={obs_dim} is not ego_dim + n_slots * slot_dim = "
                                 f"{ego_dim + n_slots * slot_dim}; pass num_cells=[...] for a plain MLP")
            self.ego_dim, self.n_slots, self.slot_dim = ego_dim, n_slots, slot_dim
            self.obs_dim = ego_dim + n_slots * slot_dim
            self._arch = dict(n_actions=n_actions, ego_dim=ego_dim, n_slots=n_slots, slot_dim=slot_dim,
                              slot_hidden=slot_hidden, ego_hidden=ego_hidden, joint_hidden=joint_hidden,
                              dueling=self.dueling, init=init)
            if prior_joint_hidden is not None:
                self._arch["prior_joint_hidden"] = prior_joint_hidden
            trunk_cls = _EnsembleTrunk
        else:  # a plain ensemble MLP over any observation size
            if obs_dim is None:
                raise ValueError("num_cells=[...] (a plain MLP) needs obs_dim, the observation size")
            _check_positive_int("obs_dim", obs_dim)
            num_cells = tuple(num_cells)
            for i, h in enumerate(num_cells):
                _check_positive_int(f"num_cells[{i}]", h)
            self.obs_dim = obs_dim
            self._arch = dict(n_actions=n_actions, obs_dim=obs_dim, num_cells=num_cells, dueling=self.dueling,
                              init=init)
            trunk_cls = _EnsembleMLPTrunk
        trunk = {k: v for k, v in self._arch.items() if k != "prior_joint_hidden"}
        prior_trunk = {**trunk, "joint_hidden": prior_joint_hidden} if prior_joint_hidden is not None else trunk
        self.f = trunk_cls(**trunk, num_members=self.total_members, frozen=False)
        self.prior = (trunk_cls(**prior_trunk, num_members=self.total_members, frozen=True)
                      if prior_scale > 0.0 else None)
        for t in (self.f, self.prior):
            if t is not None:
                t.population_size = population_size

    # ------------------------------------------------------------------ populations
    @classmethod
    def stack(cls, nets: Sequence["EnsembleQNetwork"]) -> "EnsembleQNetwork":
        """A population of ``S = len(nets)`` agents in one network: agent ``s``'s members are
        ``nets[s]``'s (copied), at member indices ``[s K, (s+1) K)``.

        >>> a, b = EnsembleQNetwork(num_members=2), EnsembleQNetwork(num_members=2)
        >>> pop = EnsembleQNetwork.stack([a, b])
        >>> pop.population_size, pop.total_members
        (2, 4)
        >>> x = torch.rand(3, 27)
        >>> torch.equal(pop(torch.cat([x, x]))[3:], b(x))
        True
        """
        nets = list(nets)
        if not nets:
            raise ValueError("stack needs at least one network")
        first = nets[0]
        for net in nets:
            if net.population_size != 1 or net._arch != first._arch or net.num_members != first.num_members \
                    or net.prior_scale != first.prior_scale:
                raise ValueError("stack needs single-agent networks of one architecture, K and prior_scale")
        with torch.random.fork_rng(devices=[]):  # the new net's own init is overwritten below
            out = cls(num_members=first.num_members, prior_scale=first.prior_scale,
                      population_size=len(nets), **first._arch)
        out.load_state_dict({k: torch.cat([n.state_dict()[k] for n in nets]) for k in out.state_dict()})
        return out

    def agent(self, index: int) -> "EnsembleQNetwork":
        """Agent ``index`` of the population as a single-agent network (a copy of its members).

        >>> pop = EnsembleQNetwork(num_members=2, population_size=3)
        >>> pop.agent(1).num_members, pop.agent(1).population_size
        (2, 1)
        """
        if not 0 <= index < self.population_size:
            raise IndexError(f"agent index {index} outside [0, {self.population_size})")
        with torch.random.fork_rng(devices=[]):
            out = type(self)(num_members=self.num_members, prior_scale=self.prior_scale, **self._arch)
        out.load_state_dict(slice_members(self.state_dict(), index, self.num_members))
        return out

    def trunk_weight_names(self) -> list[str]:
        """Names (relative to the net) of ``f``'s tensors in the order ``net.f.functional`` takes them
        (``net.f.weights()``); the prior's are the same with ``"prior."`` for ``"f."``.

        >>> EnsembleQNetwork(num_members=2).trunk_weight_names()[:3]
        ['f.slot_layers.0.weight', 'f.slot_layers.0.bias', 'f.slot_layers.1.weight']
        """
        return [f"f.{n}" for n in self.f.weight_names()]

    def _grouped(self, observation: Tensor) -> Tensor:
        """``[*B, O]`` → ``[S K, n', O]``: every agent's K members on its own contiguous group of ``n = B/S``
        rows, zero-padded to ``n' ≥ n`` rows so that every agent's block of every activation is a multiple
        of 64 bytes (:func:`_padded_rows`): then all agents go through one batched pass, each bit for bit
        what it gets alone (see ``_TrunkBase._run_agents``). :meth:`_ungrouped` drops the padding."""
        S, K, O = self.population_size, self.num_members, self.obs_dim
        obs_NO = observation.reshape(-1, O)
        N = obs_NO.shape[0]
        if N % S:
            raise ValueError(f"a population of {S} agents needs a batch divisible by {S}, got {N} rows")
        n = N // S
        n_pad = _padded_rows(K, n, obs_NO.element_size())
        x = obs_NO.view(S, 1, n, O)
        if n_pad != n:
            x = torch.cat([x, x.new_zeros(S, 1, n_pad - n, O)], dim=2)
        return x.expand(S, K, n_pad, O).reshape(S * K, n_pad, O)

    def _ungrouped(self, x_KNA: Tensor, batch_B) -> Tensor:
        S, K = self.population_size, self.num_members
        n = math.prod(batch_B) // S
        x = x_KNA.reshape(S, K, -1, x_KNA.shape[-1])[:, :, :n].transpose(1, 2)
        return x.reshape(*batch_B, K, x_KNA.shape[-1])

    def prior_values(self, observation: Tensor) -> Tensor:
        """The frozen prior ``p(s; θ̂_k)`` (without β) of every member of each row's agent, acting layout:
        ``[*B, O]`` → ``[*B, K, A]`` (a population's rows in contiguous groups, as in :meth:`forward`).
        What the replay memory stores at insertion so that no update runs the prior network.
        ``None`` without a prior.

        >>> net = EnsembleQNetwork(num_members=3)
        >>> net.prior_values(torch.zeros(4, 27)).shape
        torch.Size([4, 3, 6])
        """
        if self.prior is None:
            return None
        if observation.shape[-1:] != (self.obs_dim,):
            raise ValueError(f"observation must have last dim {self.obs_dim}, got {tuple(observation.shape)}")
        with torch.no_grad():
            return self._ungrouped(self.prior(self._grouped(observation)), observation.shape[:-1])

    def _q_KNA(self, obs_KNO: Tensor) -> Tensor:
        q_KNA = self.f(obs_KNO)
        if self.prior is not None:
            with torch.no_grad():
                p_KNA = self.prior(obs_KNO)
            q_KNA = q_KNA + self.prior_scale * p_KNA
        return q_KNA

    def forward(self, observation: Tensor, *, member_aligned: bool = False) -> Tensor:
        K, O = self.total_members, self.obs_dim
        if observation.shape[-1:] != (O,):
            raise ValueError(f"observation must have last dim {O}, got shape {tuple(observation.shape)}")
        if member_aligned and (observation.dim() < 2 or observation.shape[0] != K):
            raise ValueError(
                f"member_aligned=True expects observation [K={K}, *M, {O}] (row k for member k), "
                f"got shape {tuple(observation.shape)}"
            )
        try:
            if member_aligned:
                batch_M = observation.shape[1:-1]
                q_KNA = self._q_KNA(observation.reshape(K, -1, O))
                return q_KNA.reshape(K, *batch_M, self.n_actions)
            return self._ungrouped(self._q_KNA(self._grouped(observation)), observation.shape[:-1])
        except RuntimeError:
            weight_dtype = self.f.layers()[0].weight.dtype
            if observation.dtype != weight_dtype:  # else torch's "Input dtypes must be the same" names nothing
                raise TypeError(f"observation is {observation.dtype} but the network's weights are {weight_dtype}: "
                                f"pass observation.to({weight_dtype})") from None
            raise

    def extra_repr(self) -> str:
        pop = f", population_size={self.population_size}" if self.population_size > 1 else ""
        return f"num_members={self.num_members}, prior_scale={self.prior_scale}, n_actions={self.n_actions}{pop}"


def slice_members(state: dict, index: int, num_members: int) -> dict:
    """Agent ``index``'s part of a population's state dict (its members, or with ``num_members`` = rows per
    agent its environment rows): every tensor's entries
    ``[index K, (index+1) K)`` along dim 0 (network weights, their Adam moments); other entries as they are."""
    lo = index * num_members
    return {
        k: v[lo : lo + num_members].clone() if isinstance(v, Tensor) and v.dim() > 0 else v
        for k, v in state.items()
    }


class EnsembleQNetworkMode(nn.Module):
    """Binds an :class:`EnsembleQNetwork` to one mode: ``forward(obs) = net(obs, member_aligned=...)``.

    Holds ``net`` as a submodule, so two wrappers around one net share its parameters.

    >>> net = EnsembleQNetwork(num_members=2)
    >>> EnsembleQNetworkMode(net, member_aligned=True)(torch.zeros(2, 4, 27)).shape
    torch.Size([2, 4, 6])
    """

    def __init__(self, net: EnsembleQNetwork, *, member_aligned: bool) -> None:
        super().__init__()
        self.net = net
        self.member_aligned = bool(member_aligned)

    def forward(self, observation: Tensor) -> Tensor:
        return self.net(observation, member_aligned=self.member_aligned)

    def extra_repr(self) -> str:
        return f"member_aligned={self.member_aligned}"


def make_ensemble_value_module(
    net: EnsembleQNetwork,
    *,
    member_aligned: bool,
    observation_key="observation",
    action_value_key="action_value",
) -> TensorDictModule:
    """Wrap ``net`` in a :class:`~tensordict.nn.TensorDictModule` in the given mode.

    Reads ``observation_key`` (``[*B, 27]`` acting / ``[K, *M, 27]`` member-aligned), writes
    ``action_value_key`` (``[*B, K, A]`` / ``[K, *M, A]``). Modules built from one ``net`` share its
    parameters (e.g. an acting module for the collector and a member-aligned one for the loss).

    >>> from tensordict import TensorDict
    >>> net = EnsembleQNetwork(num_members=3)
    >>> module = make_ensemble_value_module(net, member_aligned=False)
    >>> module(TensorDict(observation=torch.zeros(4, 27), batch_size=[4]))["action_value"].shape
    torch.Size([4, 3, 6])
    >>> train = make_ensemble_value_module(net, member_aligned=True)
    >>> train(TensorDict(observation=torch.zeros(3, 8, 27), batch_size=[3, 8]))["action_value"].shape
    torch.Size([3, 8, 6])
    """
    return TensorDictModule(
        EnsembleQNetworkMode(net, member_aligned=member_aligned),
        in_keys=[observation_key],
        out_keys=[action_value_key],
    )
