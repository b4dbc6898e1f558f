"""A LeRobot-style policy around a nina model: duck-typed, no dependency on lerobot or torch.

    from nina.lerobot import NinaPolicy
    policy = NinaPolicy.from_pretrained("models/mt10-mlp.safetensors", backend="cpu")
    policy.reset()
    action = policy.select_action({"observation.state": state[None], "task_index": [task_id]})  # [1, D]

It follows LeRobot's `PreTrainedPolicy` surface where a flow policy can:

- `select_action(batch)`: one action per call from an action queue; when the queue is empty the policy
  predicts a new chunk and queues its first `n_action_steps` actions (LeRobot's semantics: the chunk is
  executed open loop, then the next observation is used);
- `predict_action_chunk(batch)`: a whole chunk [B, T, D], without touching the queue;
- `reset(seed=None)`: empties the queue (call it when the environment resets); with a seed it also
  restarts the model's noise stream, so an episode is reproducible;
- `log_prob(batch)`: the exact log-likelihood of `batch[action_key]` (a NinA extra).

`batch` is a dict of arrays: numpy, anything with `__array__`, or torch tensors. The observation is
`batch[observation_key]` ([B, S] or [S]): the raw state for models with an observation encoder, else the
embedding h. Task ids come from `batch[task_key]` when present, else the `task` given at construction.
Results are numpy float32, or torch tensors (on the observation's device) when the observation was a
torch tensor. With `unnormalize=True` (default) actions are mapped from the flow's [-1, 1] to the task's
units with the model's `action_stats` when it has them (as `nina serve` clients do).
"""
import collections
import os
import types

import numpy as np

from ._nina import load as _load

__all__ = ["NinaPolicy"]


def _is_torch(x):
    return type(x).__module__.split(".", 1)[0] == "torch"


def _to_numpy(x):
    """(array, torch device or None): a torch tensor is read without a copy when it is on the CPU."""
    if _is_torch(x):
        return x.detach().cpu().numpy(), x.device
    return np.asarray(x), None


def _out(a, device):
    if device is None:
        return a
    import torch  # the input was a torch tensor, so torch is importable
    return torch.from_numpy(np.ascontiguousarray(a)).to(device)


class NinaPolicy:
    """A nina policy with LeRobot's `select_action` / `predict_action_chunk` / `reset`."""

    name = "nina"

    def __init__(self, policy, *, n_action_steps=None, observation_key="observation.state", action_key="action",
                 task_key="task_index", task=0, temperature=1.0, unnormalize=True):
        self.policy = policy
        cfg = policy.config
        self.chunk_size = int(cfg["act_window_size"])
        self.action_dim = int(cfg["action_dim"])
        if n_action_steps is None:
            n_action_steps = self.chunk_size
        n_action_steps = int(n_action_steps)
        if not 1 <= n_action_steps <= self.chunk_size:
            raise ValueError(f"n_action_steps must be between 1 and the chunk size {self.chunk_size}, "
                             f"got {n_action_steps}")
        self.n_action_steps = n_action_steps
        self.observation_key = observation_key
        self.action_key = action_key
        self.task_key = task_key
        self.task = task
        self.temperature = float(temperature)
        # The runtime maps units (Policy.to_task_units / to_flow_units, one implementation).
        self._units = bool(unnormalize and policy.action_stats)
        self._has_encoder = policy.encoder is not None
        self._queue = collections.deque()
        self._queue_batch = None
        # What LeRobot code reads from a policy's config.
        self.config = types.SimpleNamespace(
            type="nina", chunk_size=self.chunk_size, n_action_steps=n_action_steps, n_obs_steps=1,
            action_dim=self.action_dim, observation_key=observation_key, action_key=action_key,
            task_key=task_key, temperature=self.temperature, backend=policy.backend, flow=cfg)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, backend="auto", config=None, adapter=None,
                        n_action_steps=None, observation_key="observation.state", action_key="action",
                        task_key="task_index", task=0, temperature=1.0, unnormalize=True, seed=None):
        """Loads a model file (or a folder holding `model.safetensors`, LeRobot's layout, or a preset name)
        with `nina.load`; `seed` restarts the noise stream."""
        path = os.fspath(pretrained_name_or_path)
        if os.path.isdir(path):
            path = os.path.join(path, "model.safetensors")
        p = _load(path, backend, config, adapter=adapter)
        if seed is not None:
            p.reset(int(seed))
        return cls(p, n_action_steps=n_action_steps, observation_key=observation_key, action_key=action_key,
                   task_key=task_key, task=task, temperature=temperature, unnormalize=unnormalize)

    # LeRobot's evaluation scripts call these on any policy.
    def eval(self):
        return self

    def train(self, mode=True):
        return self

    def to(self, *args, **kwargs):
        return self

    def reset(self, seed=None):
        """Empties the action queue; with `seed`, also restarts the noise stream."""
        self._queue.clear()
        self._queue_batch = None
        if seed is not None:
            self.policy.reset(int(seed))

    def _observation(self, batch):
        try:
            return batch[self.observation_key]
        except KeyError:
            raise KeyError(f"the batch has no `{self.observation_key}` (keys: {sorted(batch)}); "
                           f"set observation_key") from None

    def _inputs(self, batch):
        obs, device = _to_numpy(self._observation(batch))
        kw = {}
        if self._has_encoder:
            kw["obs"] = obs
            t = batch.get(self.task_key, self.task) if hasattr(batch, "get") else self.task
            if t is None:
                t = self.task
            t, _ = _to_numpy(t)
            kw["task"] = t.reshape(-1).astype(np.int64) if t.ndim else int(t)
        else:
            kw["h"] = obs
        return kw, obs.ndim == 1, device

    def _unnormalize(self, a):
        return self.policy.to_task_units(a) if self._units else a

    def _chunk(self, batch):
        kw, single, device = self._inputs(batch)
        actions, _ = self.policy.sample(n=1, temperature=self.temperature, **kw)
        # [B, 1, T, D] -> [B, T, D]; [1, T, D] -> [T, D]
        chunk = actions[..., 0, :, :] if not single else actions[0]
        return self._unnormalize(chunk), single, device

    def predict_action_chunk(self, batch):
        """A chunk of T actions per observation: [B, T, D] (or [T, D] for one unbatched observation)."""
        chunk, _, device = self._chunk(batch)
        return _out(chunk, device)

    def select_action(self, batch):
        """The next action from the queue, [B, D] (or [D]); a new chunk is predicted when it is empty."""
        if not self._queue:
            chunk, single, device = self._chunk(batch)
            steps = chunk[None] if single else chunk               # [B, T, D]
            self._queue_batch = (steps.shape[0], single)
            for t in range(self.n_action_steps):
                self._queue.append(steps[:, t])
        else:
            x = self._observation(batch)
            shape = tuple(x.shape) if hasattr(x, "shape") else np.shape(x)
            single = len(shape) == 1
            device = x.device if _is_torch(x) else None
            b = 1 if single else int(shape[0])
            if (b, single) != self._queue_batch:
                raise ValueError(f"the queued actions are for a batch of {self._queue_batch[0]}, this batch "
                                 f"has {b}: call reset() when the batch changes")
        a = self._queue.popleft()
        return _out(a[0] if single else a, device)

    def log_prob(self, batch):
        """log p(batch[action_key] | observation) in nats: [B] (or a scalar array for one observation).
        Actions are in the task's units when the model has action_stats and unnormalize is on."""
        kw, single, _ = self._inputs(batch)
        a, _ = _to_numpy(batch[self.action_key])
        a = np.asarray(a, np.float32)
        if self._units:
            a = self.policy.to_flow_units(a)
        return self.policy.log_prob(actions=a, **kw)

    def __repr__(self):
        return (f"NinaPolicy({self.policy!r}, n_action_steps={self.n_action_steps}, "
                f"observation_key={self.observation_key!r})")
