"""Reading the pickles peers distribute (S3D ``processed_data`` files, P3IV's split file) without running code.

A pickle can name any importable callable and call it while loading. :func:`load_plain_pickle` refuses
every such name except, when asked, the handful numpy uses to rebuild arrays and scalars, so a file can
hold only plain values (dicts, lists, tuples, strings, numbers) and numpy arrays: a file that names
anything else is refused before the name is imported.

Examples:
    >>> import pickle, numpy as np
    >>> data = pickle.dumps({"frames_features": np.zeros((2, 3), np.float32), "num_steps": 2})
    >>> out = load_plain_pickle(data, arrays=True)
    >>> out["frames_features"].shape, out["num_steps"]
    ((2, 3), 2)
    >>> load_plain_pickle(pickle.dumps(print))
    Traceback (most recent call last):
    ...
    _pickle.UnpicklingError: refused to load builtins.print (only plain values and numpy arrays are read)
"""

from __future__ import annotations

import io
import pickle
import warnings

#: What numpy's pickles of arrays, dtypes and scalars name (numpy 1.x and 2.x module paths), and how
#: protocol 2 writes bytes (``_codecs.encode(text, "latin1")``).
NUMPY_GLOBALS = frozenset(
    (module, name)
    for core in ("numpy.core", "numpy._core")
    for module, name in ((f"{core}.multiarray", "_reconstruct"), (f"{core}.multiarray", "scalar"),
                         (f"{core}.numeric", "_frombuffer"))
) | {("numpy", "ndarray"), ("numpy", "dtype"), ("_codecs", "encode")}


class _PlainUnpickler(pickle.Unpickler):
    def __init__(self, file, allowed: frozenset):
        super().__init__(file)
        self._allowed = allowed

    def find_class(self, module: str, name: str):
        if (module, name) not in self._allowed:
            raise pickle.UnpicklingError(f"refused to load {module}.{name} (only plain values and numpy arrays are read)")
        with warnings.catch_warnings():  # numpy 2 warns when numpy.core (a numpy 1 file's path) is imported
            warnings.simplefilter("ignore", DeprecationWarning)
            return super().find_class(module, name)

    def persistent_load(self, pid):
        raise pickle.UnpicklingError("refused a persistent id (only plain values and numpy arrays are read)")


def load_plain_pickle(data: bytes, arrays: bool = False):
    """The object pickled in ``data``, if it is made of plain values (and numpy arrays with ``arrays=True``).

    Raises ``pickle.UnpicklingError`` for a pickle naming anything else, and the errors of a damaged
    pickle (``EOFError``, ``ValueError``, ...) as they come; callers turn them into one line naming the file.
    """
    return _PlainUnpickler(io.BytesIO(data), NUMPY_GLOBALS if arrays else frozenset()).load()
