"""CasADi functions generated to C, compiled once with the system's C compiler and cached on disk.

`compile_functions` writes one C file for a group of functions, compiles it to a shared library in a cache
directory keyed by the SHA-256 of the C source, the compiler and its flags, and loads each function back with
`casadi.external`. A second call with the same functions finds the library and compiles nothing. Without a C
compiler (or when compilation fails) the functions are returned as they are, evaluated by CasADi's virtual machine,
and the reason is recorded in `CompiledGroup.fallback_reason`.

Cache directory: ``$PULLEY_VERIFY_CACHE`` if set, else ``$XDG_CACHE_HOME/pulley-verify`` (``~/.cache/pulley-verify``).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

#: Flags of the C compiler; part of the cache key.
C_FLAGS = ("-O3", "-fPIC", "-shared", "-fno-math-errno")
#: codegen modes: "auto" compiles when a compiler is found, "never" keeps the VM, "always" fails without a compiler.
CODEGEN_MODES = ("auto", "never", "always")


class CodegenError(RuntimeError):
    """Compilation was required (mode "always") but is not possible."""


@dataclass
class CompiledGroup:
    """Functions of one group, compiled (``compiled`` True) or as given, with what it cost."""

    group: str
    functions: dict[str, ca.Function]
    compiled: bool
    library: Path | None = None
    cache_hit: bool = False
    generate_seconds: float = 0.0
    compile_seconds: float = 0.0
    fallback_reason: str = ""
    sizes: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict:
        # the library's file name: its folder is the machine's cache (`cache_dir`), not part of a result
        return {"compiled": self.compiled, "cache_hit": self.cache_hit,
                "library": self.library.name if self.library else "",
                "generate_s": self.generate_seconds, "compile_s": self.compile_seconds,
                "fallback_reason": self.fallback_reason, **self.sizes}


def cache_dir() -> Path:
    """Directory of compiled libraries (created on demand)."""
    env = os.environ.get("PULLEY_VERIFY_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pulley-verify"


def find_compiler() -> str | None:
    """Path of the C compiler (``$CC``, else cc or gcc), or None."""
    for candidate in (os.environ.get("CC"), "cc", "gcc"):
        if candidate and shutil.which(candidate):
            return shutil.which(candidate)
    return None


def _compiler_identity(compiler: str) -> str:
    try:
        out = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30, check=False)
    except (OSError, subprocess.SubprocessError):
        return compiler
    return compiler + "\n" + out.stdout.splitlines()[0] if out.stdout else compiler


def compile_functions(group: str, functions: list[ca.Function], mode: str = "auto") -> CompiledGroup:
    """Compile ``functions`` (CasADi functions with distinct names) into one cached library named after ``group``."""
    if mode not in CODEGEN_MODES:
        raise ValueError(f"codegen mode must be one of {CODEGEN_MODES}, not {mode!r}")
    given = {f.name(): f for f in functions}
    if mode == "never":
        return CompiledGroup(group, given, compiled=False, fallback_reason="codegen disabled")
    compiler = find_compiler()
    if compiler is None:
        if mode == "always":
            raise CodegenError("no C compiler found (set CC or install gcc)")
        return CompiledGroup(group, given, compiled=False, fallback_reason="no C compiler found")
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="pulley-verify-codegen-") as tmp:
        source_name = f"{group}.c"
        generator = ca.CodeGenerator(source_name, {"with_header": False})
        for function in functions:
            generator.add(function)
        generated = Path(generator.generate(tmp + os.sep))
        source = generated.read_bytes()
        generate_seconds = time.perf_counter() - start
        key = hashlib.sha256(source + _compiler_identity(compiler).encode() + " ".join(C_FLAGS).encode()
                             + ca.__version__.encode()).hexdigest()[:20]
        directory = cache_dir()
        library = directory / f"{group}-{key}.so"
        result = CompiledGroup(group, given, compiled=False, library=library, generate_seconds=generate_seconds,
                               sizes={"c_source_bytes": len(source)})
        if library.exists():
            result.cache_hit = True
        else:
            directory.mkdir(parents=True, exist_ok=True)
            partial = directory / f".{library.name}.{os.getpid()}.tmp"
            t0 = time.perf_counter()
            process = subprocess.run([compiler, *C_FLAGS, str(generated), "-o", str(partial), "-lm"],
                                     capture_output=True, text=True, check=False)
            result.compile_seconds = time.perf_counter() - t0
            if process.returncode != 0:
                partial.unlink(missing_ok=True)
                last = (process.stderr.strip().splitlines() or ["no message"])[-1]
                reason = f"{Path(compiler).name} failed: {last}"
                if mode == "always":
                    raise CodegenError(reason)
                result.fallback_reason = reason
                return result
            os.replace(partial, library)  # atomic: a concurrent reader sees no half-written library
    result.functions = {name: ca.external(name, str(library)) for name in given}
    result.compiled = True
    return result


class BufferedCall:
    """A CasADi function evaluated on preallocated numpy buffers (`casadi.Function.buffer`), with dense outputs.

    Python-to-CasADi conversions cost more than the compiled evaluation itself (about 0.5 ms of a 0.6 ms
    linearization at N = 24), so inputs are copied into fixed arrays bound once, and the outputs' nonzeros are
    scattered into dense arrays by precomputed indices. Inputs must be dense; outputs are returned as new
    ``(rows, cols)`` arrays (column-major semantics of CasADi preserved). Not thread-safe: one buffer per instance.
    """

    def __init__(self, function: ca.Function) -> None:
        self.function = function
        for i in range(function.n_in()):
            if not function.sparsity_in(i).is_dense():
                raise ValueError(f"input {function.name_in(i)} of {function.name()} must be dense")
        self._buffer, self._evaluate = function.buffer()
        self._args = [np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
        self._nonzeros = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        for i, array in enumerate(self._args):
            self._buffer.set_arg(i, memoryview(array))
        for i, array in enumerate(self._nonzeros):
            self._buffer.set_res(i, memoryview(array))
        self._shapes, self._scatter = [], []
        for i in range(function.n_out()):
            sparsity = function.sparsity_out(i)
            rows, cols = sparsity.get_triplet()
            self._shapes.append(sparsity.shape)
            rows, cols = np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)
            self._scatter.append(cols * sparsity.shape[0] + rows)

    def __call__(self, *inputs) -> list[np.ndarray]:
        """Outputs as dense float arrays of the functions' shapes (column-major order, as CasADi's)."""
        for array, value in zip(self._args, inputs, strict=True):
            array[:] = np.ravel(value, order="F")
        self._evaluate()
        outputs = []
        for nonzeros, shape, scatter in zip(self._nonzeros, self._shapes, self._scatter, strict=True):
            dense = np.zeros(shape[0] * shape[1])
            dense[scatter] = nonzeros
            outputs.append(dense.reshape(shape, order="F"))
        return outputs
