"""Typed fields out of TOML files: every error names the file, the field and what was expected
(ConfigError; the CLI turns it into one line and exit code 2). Used by the scenario
(common.scenario), the faults (common.faults) and the stack (deploy.stack) readers.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np


class ConfigError(ValueError):
    """A config file is unreadable or a field is missing or out of range."""

    def __init__(self, source: str, fld: str, problem: str):
        self.source, self.field, self.problem = source, fld, problem
        super().__init__(f"{source}: {fld}: {problem}")


class _Reader:
    """Reads typed fields out of a TOML table, naming the dotted path on error."""

    def __init__(self, source: str, table: dict, prefix: str = ""):
        self.source, self.table, self.prefix = source, table, prefix
        self.used: set[str] = set()

    def path(self, key: str) -> str:
        return f"{self.prefix}{key}"

    def fail(self, key: str, problem: str) -> ConfigError:
        return ConfigError(self.source, self.path(key), problem)

    def sub(self, key: str, required: bool = False) -> _Reader:
        v = self.table.get(key, None)
        self.used.add(key)
        if v is None:
            if required:
                raise self.fail(key, "missing table")
            v = {}
        if not isinstance(v, dict):
            raise self.fail(key, f"expected a table, got {type(v).__name__}")
        return _Reader(self.source, v, self.path(key) + ".")

    def get(self, key: str, default: Any = ..., ) -> Any:
        self.used.add(key)
        if key not in self.table:
            if default is ...:
                raise self.fail(key, "missing")
            return default
        return self.table[key]

    def num(self, key: str, default: Any = ..., lo: float | None = None, hi: float | None = None,
            lo_open: bool = False, integer: bool = False) -> float:
        v = self.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.fail(key, f"expected a number, got {v!r}")
        if integer and not float(v).is_integer():
            raise self.fail(key, f"expected an integer, got {v!r}")
        if not math.isfinite(v):
            raise self.fail(key, f"expected a finite number, got {v!r}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.fail(key, f"expected {'>' if lo_open else '>='} {lo}, got {v!r}")
        if hi is not None and v > hi:
            raise self.fail(key, f"expected <= {hi}, got {v!r}")
        return int(v) if integer else float(v)

    def boolean(self, key: str, default: Any = ...) -> bool:
        v = self.get(key, default)
        if not isinstance(v, bool):
            raise self.fail(key, f"expected true or false, got {v!r}")
        return v

    def choice(self, key: str, options: tuple[str, ...], default: Any = ...) -> str:
        v = self.get(key, default)
        if v not in options:
            raise self.fail(key, f"expected one of {', '.join(options)}, got {v!r}")
        return v

    def points(self, key: str, default: Any = ..., width: int = 2) -> np.ndarray:
        """A list of [x, y] (or width-long) rows -> array of shape (rows, width)."""
        v = self.get(key, default)
        if not isinstance(v, list) or not v:
            raise self.fail(key, f"expected a non-empty list of [{', '.join('xyz'[:width] if width < 4 else 'txy')}] points, got {v!r}")
        out = []
        for k, p in enumerate(v):
            if (not isinstance(p, list) or len(p) != width
                    or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in p)
                    or not all(math.isfinite(c) for c in p)):
                raise ConfigError(self.source, f"{self.path(key)}[{k}]",
                                  f"expected {width} finite numbers, got {p!r}")
            out.append([float(c) for c in p])
        return np.array(out)

    def vec2(self, key: str, default: Any = ...) -> tuple[float, float]:
        v = self.get(key, default)
        if (not isinstance(v, list | tuple) or len(v) != 2
                or not all(isinstance(c, int | float) and not isinstance(c, bool) and math.isfinite(c) for c in v)):
            raise self.fail(key, f"expected [x, y] of finite numbers, got {v!r}")
        return (float(v[0]), float(v[1]))

    def check_unknown(self) -> None:
        extra = sorted(set(self.table) - self.used)
        if extra:
            raise self.fail(extra[0], "unknown field")


def _dataclass_from(reader: _Reader, cls: type, numeric_bounds: dict[str, dict]) -> Any:
    kwargs = {}
    for name, f in cls.__dataclass_fields__.items():
        default = f.default
        if name not in reader.table:
            continue
        if isinstance(default, bool):
            kwargs[name] = reader.boolean(name)
        elif isinstance(default, str):
            kwargs[name] = reader.choice(name, numeric_bounds.get(name, {}).get("choices", (default,)))
        elif isinstance(default, int | float):
            b = numeric_bounds.get(name, {})
            kwargs[name] = reader.num(name, integer=isinstance(default, int), **b)
        else:
            kwargs[name] = reader.get(name)
    return cls(**kwargs)


def read_toml(path: str | Path, what: str) -> dict:
    """A TOML file as a dict; ConfigError naming the file for missing, unreadable or bad TOML."""
    src = str(path)
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise ConfigError(src, "(file)", f"no such {what} file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(src, "(file)", f"unreadable: {e}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(src, "(file)", f"not valid TOML: {e}") from None


def _positive(r: _Reader, key: str, x: Any, k: int) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) or x <= 0:
        raise ConfigError(r.source, f"{r.path(key)}[{k}]", f"expected a positive number, got {x!r}")
    return float(x)

