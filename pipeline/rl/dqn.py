"""A branching dueling double DQN (Tavakoli, Pardo & Kormushev, "Action Branching Architectures for Deep
Reinforcement Learning", AAAI 2018): a shared body, a state-value head, one advantage head per joint over the
torque levels, Q_d(s, a) = V(s) + A_d(s, a) − mean_a A_d(s, a), and a TD target per branch with double-Q
(the online network picks each branch's next action, the target network values it).

Written here rather than taken from a library: stable-baselines3's DQN takes one discrete action, and the
joint product 5^7 = 78 125 actions is too large; tianshou 2.0.1 has a branching DQN, but installing it
into the project's lock downgrades deepdiff (8.6.2 → 7.0.1), pandas (3.1.2 → 2.3.3) and filelock
(4.4.1 → 3.32.7) (`pip install --dry-run tianshou==2.0.1`), and the project only adds packages. The
network, the replay buffer and the update are small; they run in float64 on the CPU, seeded, so the same
seed gives the same policy bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

DTYPE = torch.float64


class BranchingDuelingQNet(nn.Module):
    def __init__(self, obs_dim: int, branches: int, levels: int, hidden: tuple[int, ...] = (128, 128)):
        super().__init__()
        layers: list[nn.Module] = []
        width = obs_dim
        for size in hidden:
            layers += [nn.Linear(width, size, dtype=DTYPE), nn.ReLU()]
            width = size
        self.body = nn.Sequential(*layers)
        self.value = nn.Linear(width, 1, dtype=DTYPE)
        self.advantage = nn.Linear(width, branches * levels, dtype=DTYPE)
        self.branches, self.levels = branches, levels

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """(batch, obs_dim) → Q (batch, branches, levels)."""
        h = self.body(obs)
        advantage = self.advantage(h).view(-1, self.branches, self.levels)
        return dueling(self.value(h), advantage)


def dueling(value: torch.Tensor, advantage: torch.Tensor) -> torch.Tensor:
    """Q_d(s, a) = V(s) + A_d(s, a) − mean_a A_d(s, a); value (batch, 1), advantage (batch, D, A)."""
    return value.unsqueeze(-1) + advantage - advantage.mean(dim=-1, keepdim=True)


def td_targets(
    reward: torch.Tensor,
    done: torch.Tensor,
    gamma: float | torch.Tensor,
    next_q_online: torch.Tensor,
    next_q_target: torch.Tensor,
) -> torch.Tensor:
    """Per-branch double-Q targets y_d = r + γ (1 − done) Q_d^target(s', argmax_a Q_d^online(s', a)).
    reward, done: (batch,); gamma: a float or per transition (batch,), γ^n for an n-step return;
    next_q_*: (batch, D, A) → (batch, D)."""
    choice = next_q_online.argmax(dim=-1, keepdim=True)
    next_value = next_q_target.gather(-1, choice).squeeze(-1)
    discount = gamma.unsqueeze(-1) if isinstance(gamma, torch.Tensor) else gamma
    return reward.unsqueeze(-1) + discount * (1.0 - done.unsqueeze(-1)) * next_value


class NStepAccumulator:
    """n-step returns (Sutton & Barto 2018, §7.1) for the replay: transition t is stored as (s_t, a_t,
    Σ_{i<m} γ^i r_{t+i}, s_{t+m}, done, γ^m) once m = n later steps are known, or at the episode's end with
    the m < n steps it has (truncation bootstraps from the last state; termination does not). With one step
    reward it is the ordinary one-step transition. The return reaches n decisions back at once, so a
    correction whose effect on the rendered force shows one round trip later (20-30 decisions of 10 ms at
    200-300 ms) is credited in a few updates instead of n times as many."""

    def __init__(self, n: int, gamma: float):
        if n < 1:
            raise ValueError(f"n-step returns need n >= 1, got {n}")
        self.n, self.gamma = n, gamma
        self.pending: list[tuple] = []

    def add(self, obs, action, reward: float, next_obs, terminated: bool, truncated: bool) -> list[tuple]:
        """The transitions complete after this step: (obs, action, return, next_obs, done, discount)."""
        self.pending.append((obs, action, reward))
        out = []
        if len(self.pending) == self.n or terminated or truncated:
            while self.pending and (len(self.pending) == self.n or terminated or truncated):
                ret = sum(self.gamma**i * r for i, (_, _, r) in enumerate(self.pending))
                first_obs, first_action, _ = self.pending[0]
                out.append(
                    (first_obs, first_action, ret, next_obs, terminated, self.gamma ** len(self.pending))
                )
                self.pending.pop(0)
                if not (terminated or truncated):
                    break
        return out


class ReplayBuffer:
    """A ring buffer of transitions (float64 observations, int actions per branch), sampled uniformly with
    its own seeded generator."""

    def __init__(self, capacity: int, obs_dim: int, branches: int, rng: np.random.Generator):
        self.capacity, self.rng = capacity, rng
        self.obs = np.zeros((capacity, obs_dim))
        self.next_obs = np.zeros((capacity, obs_dim))
        self.action = np.zeros((capacity, branches), dtype=np.int64)
        # the action the data took next (offline evaluation of the behaviour policy, pipeline.rl.fqi)
        self.next_action = np.zeros((capacity, branches), dtype=np.int64)
        self.reward = np.zeros(capacity)
        self.done = np.zeros(capacity)
        self.discount = np.zeros(capacity)  # γ^m of the stored m-step return (NaN-free: 0 never bootstraps)
        self.size = self.cursor = 0

    def add(
        self,
        obs,
        action,
        reward: float,
        next_obs,
        done: bool,
        discount: float | None = None,
        next_action=None,
    ) -> None:
        """discount: the bootstrap's γ^m (None: the learner's own γ, a one-step transition); next_action: the
        action taken at next_obs (None: level 0, unused by the online learner)."""
        i = self.cursor
        self.next_action[i] = 0 if next_action is None else next_action
        self.obs[i], self.action[i], self.reward[i], self.next_obs[i], self.done[i] = (
            obs,
            action,
            reward,
            next_obs,
            float(done),
        )
        self.discount[i] = np.nan if discount is None else discount
        self.cursor = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch: int) -> dict[str, torch.Tensor]:
        return self.take(self.rng.integers(0, self.size, batch))

    def take(self, index: np.ndarray) -> dict[str, torch.Tensor]:
        """The transitions at `index` as tensors (a fixed held-out batch uses it directly)."""
        return {
            "obs": torch.from_numpy(self.obs[index]),
            "action": torch.from_numpy(self.action[index]),
            "next_action": torch.from_numpy(self.next_action[index]),
            "reward": torch.from_numpy(self.reward[index]),
            "next_obs": torch.from_numpy(self.next_obs[index]),
            "done": torch.from_numpy(self.done[index]),
            "discount": torch.from_numpy(self.discount[index]),
        }


@dataclass(frozen=True)
class EpsilonSchedule:
    """ε decays linearly from `start` to `end` over `decay_steps` decisions, then stays at `end`."""

    start: float
    end: float
    decay_steps: int

    def __call__(self, step: int) -> float:
        if self.decay_steps <= 0:
            return self.end
        fraction = min(step / self.decay_steps, 1.0)
        return self.start + fraction * (self.end - self.start)


def greedy_action(
    net: BranchingDuelingQNet, obs: np.ndarray, zero_action: int | None = None, threshold: float = 0.0
) -> np.ndarray:
    """Each branch's best level for one observation. With `zero_action` and a `threshold` > 0, a branch
    leaves the zero increment only where its best level's Q exceeds the zero's by more than the threshold
    (a conservative residual: a correction must promise more than the estimation noise of Q)."""
    with torch.no_grad():
        q = net(torch.from_numpy(np.asarray(obs, dtype=np.float64)[None]))[0]
    best = q.argmax(dim=-1).numpy()
    if zero_action is None or threshold <= 0.0:
        return best
    gain = (q.max(dim=-1).values - q[:, zero_action]).numpy()
    return np.where(gain > threshold, best, zero_action)


@dataclass(frozen=True)
class PolicySpec:
    """A Q-network's greedy policy as plain data (its architecture and weights as numpy arrays), so that
    it pickles into a Ray task and is rebuilt there bit for bit: `PolicySpec.of(net).build()`."""

    obs_dim: int
    branches: int
    levels: int
    hidden: tuple[int, ...]
    state: dict[str, np.ndarray] = field(repr=False)
    zero_action: int | None = None  # with threshold > 0: the conservative greedy rule of `greedy_action`
    threshold: float = 0.0

    @classmethod
    def of(cls, net: BranchingDuelingQNet) -> PolicySpec:
        hidden = tuple(m.out_features for m in net.body if isinstance(m, nn.Linear))
        obs_dim = net.body[0].in_features if hidden else net.value.in_features
        state = {k: v.detach().cpu().numpy().copy() for k, v in net.state_dict().items()}
        return cls(obs_dim, net.branches, net.levels, hidden, state)

    def build(self) -> Callable[[np.ndarray], np.ndarray]:
        with torch.random.fork_rng():  # the layers' random initialisation must not move the caller's stream
            net = BranchingDuelingQNet(self.obs_dim, self.branches, self.levels, self.hidden)
        net.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in self.state.items()})
        net.eval()

        zero_action, threshold = self.zero_action, self.threshold

        def policy(obs: np.ndarray) -> np.ndarray:
            return greedy_action(net, obs, zero_action, threshold)

        return policy


ZERO_START_MARGIN = 1e-3


def start_at_zero(net: BranchingDuelingQNet, zero_action: int) -> None:
    """Zero the advantage head's weights and bias every branch towards `zero_action`: argmax is the zero
    increment whatever the state, until training moves the head. The value head starts at zero too: with
    rewards measured as the improvement over the base (`pipeline.rl.train`), the zero correction's value is
    0 in every state, so the network starts at the right answer for the policy it starts as."""
    with torch.no_grad():
        net.value.weight.zero_()
        net.value.bias.zero_()
        net.advantage.weight.zero_()
        bias = torch.zeros(net.branches, net.levels, dtype=DTYPE)
        bias[:, zero_action] = ZERO_START_MARGIN
        net.advantage.bias.copy_(bias.reshape(-1))


class BranchingDQN:
    """The learner: online and target networks, Adam, Huber loss averaged over branches."""

    def __init__(
        self,
        obs_dim: int,
        branches: int,
        levels: int,
        hidden: tuple[int, ...],
        lr: float,
        gamma: float,
        target_every: int,
        seed: int,
        zero_action: int | None = None,
    ):
        """zero_action: the level index of the zero increment; given, both networks start with a zero
        advantage weight and a bias that favours it by `ZERO_START_MARGIN`, so the greedy policy starts as
        no correction in every state (a residual starts as its base controller)."""
        torch.manual_seed(seed)
        self.online = BranchingDuelingQNet(obs_dim, branches, levels, hidden)
        if zero_action is not None:
            start_at_zero(self.online, zero_action)
        self.target = BranchingDuelingQNet(obs_dim, branches, levels, hidden)
        self.target.load_state_dict(self.online.state_dict())
        self.optimiser = torch.optim.Adam(self.online.parameters(), lr=lr)
        self.gamma, self.target_every, self.updates = gamma, target_every, 0
        self.branches, self.levels = branches, levels

    def greedy(self, obs: np.ndarray) -> np.ndarray:
        return greedy_action(self.online, obs)

    def act(self, obs: np.ndarray, epsilon: float, rng: np.random.Generator) -> np.ndarray:
        """ε-greedy per branch: each joint explores on its own with probability ε."""
        action = self.greedy(obs)
        explore = rng.random(self.branches) < epsilon
        random = rng.integers(0, self.levels, self.branches)
        return np.where(explore, random, action)

    def _loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The Huber TD loss (Mnih et al. 2015's clipped error) of the double-Q targets, over branches."""
        discount = batch.get("discount")
        gamma = (
            torch.where(torch.isnan(discount), torch.full_like(discount, self.gamma), discount)
            if discount is not None
            else self.gamma
        )
        with torch.no_grad():
            targets = td_targets(
                batch["reward"],
                batch["done"],
                gamma,
                self.online(batch["next_obs"]),
                self.target(batch["next_obs"]),
            )
        q = self.online(batch["obs"]).gather(-1, batch["action"].unsqueeze(-1)).squeeze(-1)
        return nn.functional.smooth_l1_loss(q, targets)

    def td_loss(self, batch: dict[str, torch.Tensor]) -> float:
        """The TD loss on `batch` without an update (the held-out batch's convergence curve)."""
        with torch.no_grad():
            return float(self._loss(batch))

    def update(self, batch: dict[str, torch.Tensor]) -> float:
        loss = self._loss(batch)
        self.optimiser.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.online.parameters(), 10.0)
        self.optimiser.step()
        self.updates += 1
        if self.updates % self.target_every == 0:
            self.target.load_state_dict(self.online.state_dict())
        return float(loss.detach())
