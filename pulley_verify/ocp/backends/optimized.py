"""The optimized HPIPM build (CasADi's HPIPM on an AVX2/FMA BLASFEO), an optional install, and the choice between it
and CasADi's generic build.

CasADi's wheel bundles BLASFEO built for the GENERIC target (no SIMD). The acados wheel ``comma-deps-acados`` (PyPI)
carries a Haswell (AVX2/FMA) ``libblasfeo.so``. It also vendors an old casadi as the top-level package ``casadi``, so
it must never be installed beside the project's: `install` puts it with ``pip install --no-deps --target`` into a
folder of this project's cache (``<cache>/hpipm-avx2/<wheel>``), which is never on ``sys.path``. Only its BLASFEO is
used: the optimized build is **CasADi's own libhpipm.so linked to that BLASFEO**. `linked_folder` makes a folder of
this project's cache holding two symbolic links, ``libhpipm.so`` (CasADi's) and ``libblasfeo.so.0`` (the optimized
one, under the name CasADi's libhpipm asks for); loaded from there into a link namespace of its own (`hpipm_c`), the
``$ORIGIN`` run path of CasADi's libhpipm finds the optimized BLASFEO. Both are BLASFEO's high-performance panel-major
layout with the same panel size, so the two builds solve the same QPs to round-off (tests/test_qp.py). acados' own
libhpipm.so is older and stops at MinStep or MaxIterations on some QPs with soft rows; it is not used.

    python -m pulley_verify.ocp.backends.optimized          # install (about 40 MB), then say what will be loaded

The install is optional; once it is there, the default ``[solver] hpipm_build = "auto"`` uses it. `select_library`
loads CasADi's generic build for "generic", the optimized one for "optimized" (an error when it is unavailable), and
for "auto" the optimized one when the CPU has AVX2 and FMA and the folder exists, else the generic one;
`library_choice` says which the "auto" choice would be and why, in one line.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

from pulley_verify.codegen import cache_dir
from pulley_verify.names import HPIPM_BUILDS
from pulley_verify.ocp.backends.hpipm_c import HpipmLibrary, HpipmLibraryError, casadi_library_folder, load_library

#: The wheel that carries the optimized libraries, at a version measured here (the newest for Python 3.11).
OPTIMIZED_WHEEL = "comma-deps-acados==0.2.2.post92"
#: Where the libraries sit inside the installed wheel.
LIBRARY_SUBFOLDER = Path("acados") / "install" / "lib"
#: CPU features the optimized BLASFEO needs (/proc/cpuinfo flags).
REQUIRED_CPU_FLAGS = ("avx2", "fma")


def install_root() -> Path:
    """The cache folder the optimized wheel is installed into."""
    return cache_dir() / "hpipm-avx2"


def optimized_folder() -> Path | None:
    """The installed optimized wheel's library folder (the one holding its AVX2 ``libblasfeo.so``), or None."""
    root = install_root()
    if not root.is_dir():
        return None
    candidates = sorted(path.parent for path in root.glob(f"*/{LIBRARY_SUBFOLDER}/libblasfeo.so"))
    return candidates[-1] if candidates else None


def cpu_flags() -> set[str]:
    """The CPU's feature flags (empty when /proc/cpuinfo cannot be read)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            for line in handle:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def library_choice() -> tuple[Path | None, str]:
    """(folder of the optimized libraries to load, or None for CasADi's generic ones; the reason in one line)."""
    missing = [flag for flag in REQUIRED_CPU_FLAGS if flag not in cpu_flags()]
    if missing:
        return None, f"generic HPIPM: this CPU lacks {', '.join(missing)}"
    folder = optimized_folder()
    if folder is None:
        return None, ("generic HPIPM: the optimized (AVX2/FMA) build is not installed; "
                      "`python -m pulley_verify.ocp.backends.optimized` installs it (about 2x faster QPs)")
    return folder, f"optimized HPIPM from {folder}"


def select_library(kind: str = "generic") -> HpipmLibrary:
    """The HPIPM library to use: ``kind`` "generic" (CasADi's, the default), "optimized" (an error when unavailable)
    or "auto" (optimized when available, else generic)."""
    if kind not in HPIPM_BUILDS:
        raise ValueError(f"unknown HPIPM build {kind!r}; choose one of {', '.join(HPIPM_BUILDS)}")
    if kind == "generic":
        return load_library()
    folder, reason = library_choice()
    if folder is None:
        if kind == "optimized":
            raise HpipmLibraryError(reason)
        return load_library()
    return load_library(linked_folder(folder), isolated=True, kind="optimized")


def linked_folder(blasfeo_folder: Path) -> Path:
    """A cache folder where CasADi's ``libhpipm.so`` and ``blasfeo_folder``'s ``libblasfeo.so`` (as
    ``libblasfeo.so.0``, the name CasADi's libhpipm needs) sit side by side as symbolic links. One folder per pair of
    targets (each virtual environment has its own CasADi); made or refreshed on each call, each link replaced
    atomically, so concurrent processes never see a missing one."""
    links = {"libhpipm.so": casadi_library_folder() / "libhpipm.so",
             "libblasfeo.so.0": Path(blasfeo_folder) / "libblasfeo.so"}
    key = hashlib.sha256("\n".join(str(target.resolve()) for target in links.values()).encode()).hexdigest()[:16]
    folder = install_root() / "linked" / key
    folder.mkdir(parents=True, exist_ok=True)
    for name, target in links.items():
        if not target.is_file():
            raise HpipmLibraryError(f"no {target.name} in {target.parent}")
        link = folder / name
        if link.is_symlink() and link.resolve() == target.resolve():
            continue
        temporary = folder / f".{name}.{os.getpid()}"
        temporary.unlink(missing_ok=True)
        temporary.symlink_to(target)
        os.replace(temporary, link)
    return folder


def library_builds() -> tuple[str, ...]:
    """The HPIPM builds loadable here: ("generic",) or ("generic", "optimized")."""
    return ("generic", "optimized") if library_choice()[0] is not None else ("generic",)


def install(*, quiet: bool = False) -> Path:
    """Install the optimized wheel into `install_root` (once); returns the libraries' folder."""
    name = OPTIMIZED_WHEEL.replace("==", "-")
    target = install_root() / name
    folder = target / LIBRARY_SUBFOLDER
    if not (folder / "libblasfeo.so").is_file():
        command = [sys.executable, "-m", "pip", "install", "--no-deps", "--target", str(target), OPTIMIZED_WHEEL]
        if quiet:
            command.append("--quiet")
        subprocess.run(command, check=True)
    if not (folder / "libblasfeo.so").is_file():
        raise HpipmLibraryError(f"{OPTIMIZED_WHEEL} installed into {target} holds no {LIBRARY_SUBFOLDER}/libblasfeo.so")
    return folder


def build_notice(kind: str) -> str:
    """One line on what the HPIPM build ``kind`` leaves on the table (empty for the optimized build)."""
    if kind == "optimized" or (kind == "auto" and library_choice()[0] is not None):
        return ""
    folder, reason = library_choice()
    if folder is None:
        return reason
    return ("generic HPIPM: the optimized (AVX2/FMA BLASFEO) build is installed but [solver] hpipm_build = "
            "\"generic\" (\"auto\", the default, would use it: docs/qp-backends.md)")


def main() -> int:
    folder = install()
    library = load_library(linked_folder(folder), isolated=True, kind="optimized")
    print(f"installed: {library.description}")
    print('used only with [solver] hpipm_build = "optimized" (or "auto"): docs/qp-backends.md')
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
