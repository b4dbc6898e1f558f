"""nina: NinA normalizing-flow action decoders in-process, numpy in and out, no PyTorch needed.

    import nina
    p = nina.load("models/lasa-mlp.safetensors", backend="cpu")
    actions, logp = p.sample(obs=[0.5, -0.3], task=13, n=4, seed=7)   # [4, 10, 2], [4]
    x = p.sample_with_noise(h, z, clamp=False)                         # z: [B, n, T, D] or [B, T, D]
    lp = p.log_prob(h, actions)                                        # [B, n] or [B]
    z = p.latent(h, actions)

Every call goes through the runtime's policy layer (the rules, limits and messages of the `nina` CLI and
server); the GIL is released while the model runs. `nina.lerobot.NinaPolicy` is a LeRobot-style wrapper.
docs/python.md has the details.
"""
from ._errors import (BackendError, ConfigError, FileError, InputError, MissingFileError, ModelError,
                      NinaError, NonFiniteError, OutOfMemoryError)
from ._nina import BUILD, Policy, __version__, load, to_flow_units, to_task_units

__all__ = ["load", "Policy", "to_task_units", "to_flow_units", "BUILD", "__version__", "NinaError", "InputError", "NonFiniteError",
           "ModelError", "ConfigError", "FileError", "MissingFileError", "BackendError", "OutOfMemoryError",
           "lerobot"]


def __getattr__(name):
    # `nina.lerobot` without an explicit import (it imports nothing heavy, but only when asked).
    if name == "lerobot":
        import importlib
        return importlib.import_module(".lerobot", __name__)
    raise AttributeError(f"module 'nina' has no attribute {name!r}")
