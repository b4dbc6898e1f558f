"""The exceptions nina raises. Every message is the runtime's own (the text the `nina` CLI prints after
`error:` and its context), and every class is also the builtin a Python caller would catch:

    NinaError(Exception)                     any error from the runtime
    +-- InputError(NinaError, ValueError)    a request the policy's rules refuse: shapes, lengths, NaN or
    |                                        infinity, limits, task ids, temperature
    +-- NonFiniteError(NinaError, ValueError)  a result that would hold NaN or infinity (the inputs drive
    |                                        the model past the range of f32); never returned as a success
    +-- ModelError(NinaError, ValueError)    a file that is not a model this build can run (format,
    |                                        tensors, shapes, dtypes, metadata, a baseline without burn)
    +-- ConfigError(NinaError, ValueError)   a hyperparameter or option value (config.json fields, an
    |                                        unknown backend name, an unknown limit)
    +-- FileError(NinaError, OSError)        a file that cannot be read (`errno` set from the OS)
    |   +-- MissingFileError(FileError, FileNotFoundError)
    +-- BackendError(NinaError, RuntimeError)  an execution path that failed or is not in this build
    +-- OutOfMemoryError(NinaError, MemoryError)  a request whose buffers this machine cannot allocate,
                                             whatever the limits were raised to

Arguments that are not arrays of numbers at all (strings, booleans, complex) raise TypeError.
"""

__all__ = ["NinaError", "InputError", "NonFiniteError", "ModelError", "ConfigError", "FileError",
           "MissingFileError", "BackendError", "OutOfMemoryError"]


class NinaError(Exception):
    """Base class of every error the nina runtime raises."""


class InputError(NinaError, ValueError):
    """A request the policy's rules refuse (shapes, lengths, non-finite values, limits, task ids)."""


class NonFiniteError(NinaError, ValueError):
    """A result that would contain NaN or infinity; the message names the sample and where it appeared."""


class ModelError(NinaError, ValueError):
    """A file that is not a model this build can run."""


class ConfigError(NinaError, ValueError):
    """A hyperparameter or option value (config.json, backend name, limits)."""


class FileError(NinaError, OSError):
    """A file that cannot be read or written; `errno` is the OS's error number."""


class MissingFileError(FileError, FileNotFoundError):
    """A model or config file that does not exist."""


class BackendError(NinaError, RuntimeError):
    """An execution path that failed, or that this build does not have."""


class OutOfMemoryError(NinaError, MemoryError):
    """A request whose buffers cannot be allocated on this machine (raising the limits does not help)."""


for _cls in (NinaError, InputError, NonFiniteError, ModelError, ConfigError, FileError, MissingFileError,
             BackendError, OutOfMemoryError):
    _cls.__module__ = "nina"  # shown as nina.InputError, and nina.InputError is where it is found
del _cls
