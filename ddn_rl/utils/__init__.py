"""Small shared helpers (atomic file writes, warning filters).

Examples:
    >>> import json, tempfile
    >>> from pathlib import Path
    >>> from ddn_rl.utils.io import atomic_write_json
    >>> path = atomic_write_json(Path(tempfile.mkdtemp()) / "results.json", {"sr": 0.5})
    >>> json.loads(path.read_text()), sorted(p.name for p in path.parent.iterdir())
    ({'sr': 0.5}, ['results.json'])
"""
