"""The build cache: keyed by content (not by checkout), one compile for many processes, no half-built library."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from motionparallax.accel import build_cache
from motionparallax.accel.build_cache import BuildError, build_key, cached_build

ROOT = Path(__file__).resolve().parent.parent
KERNEL = ROOT / "motionparallax" / "accel" / "csrc" / "matching_pursuit.c"
CC = shutil.which("cc") or shutil.which("gcc")
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    path = tmp_path / "cache"
    monkeypatch.setenv("MOTIONPARALLAX_CACHE", str(path))
    return path


def counting_compiler(folder: Path) -> tuple[Path, Path]:
    """A compiler that logs each compile (not ``--version``) to a file, runs the real one, then takes
    ``$MP_TEST_CC_SLEEP`` seconds more to finish (its output is written by then)."""
    log = folder / "compiles.log"
    wrapper = folder / "cc-counting"
    wrapper.write_text(f"""#!/bin/sh
case " $* " in *" --version "*) exec {CC} "$@";; esac
echo "$$" >> {log}
{CC} "$@" || exit $?
echo "$$" >> {log}.done
exec sleep ${{MP_TEST_CC_SLEEP:-0}}
""")
    wrapper.chmod(0o755)
    return wrapper, log


def compiles(log: Path) -> int:
    return len(log.read_text().splitlines()) if log.exists() else 0


def kernel_build(cc, source: Path) -> tuple[bytes, list[str]]:
    """The kernel's build as :mod:`motionparallax.accel.kernel` asks for it (portable flags: any CPU)."""
    command = [str(cc), "-O1", "-shared", "-fPIC", "-Wno-psabi", str(source), "-lpthread", "-lm"]
    return source.read_bytes() + " ".join(command).encode(), command


def two_checkouts(tmp_path) -> list[Path]:
    copies = []
    for name in ("checkout-a", "checkout-b"):
        (tmp_path / name / "csrc").mkdir(parents=True)
        copies.append(Path(shutil.copy(KERNEL, tmp_path / name / "csrc" / KERNEL.name)))
    return copies


def test_two_checkouts_of_the_same_source_share_one_build(cache, tmp_path):
    cc, log = counting_compiler(tmp_path)
    a, b = two_checkouts(tmp_path)
    lib_a = cached_build("mp-kernel.so", *kernel_build(cc, a))
    lib_b = cached_build("mp-kernel.so", *kernel_build(cc, b))
    assert lib_a == lib_b and compiles(log) == 1
    assert [p.name for p in cache.iterdir() if not p.name.startswith(".")] == [lib_a.name]
    # ... whatever the path to the same compiler, and with the include and library folders of two installs
    other_cc = tmp_path / "bin" / "cc-counting"
    other_cc.parent.mkdir()
    shutil.copy(cc, other_cc)
    key, command = kernel_build(other_cc, b)
    with_dirs = [*command, f"-I{tmp_path / 'checkout-b'}", f"-Wl,-rpath,{tmp_path / 'checkout-b' / 'csrc'}"]
    assert build_key(key, command) == build_key(*kernel_build(cc, a))
    key_dirs = key + " ".join(with_dirs).encode()
    assert build_key(key_dirs, with_dirs) == build_key(
        key_dirs.replace(b"checkout-b", b"checkout-a"), [c.replace("checkout-b", "checkout-a") for c in with_dirs]
    )


def test_the_key_follows_the_content(cache, tmp_path):
    cc, _ = counting_compiler(tmp_path)
    a, b = two_checkouts(tmp_path)
    b.write_text(b.read_text() + "\n/* changed */\n")
    assert build_key(*kernel_build(cc, a)) != build_key(*kernel_build(cc, b))  # the source's bytes
    key, command = kernel_build(cc, a)
    flags = [c if c != "-O1" else "-O2" for c in command]
    assert build_key(key, command) != build_key(key.replace(b"-O1", b"-O2"), flags)  # the flags
    before = build_key(key, command)
    cc.write_text(cc.read_text() + "\n# another compiler\n")
    assert build_key(key, command) != before  # the compiler's identity


def test_a_bare_compiler_name_is_keyed_by_its_identity_not_by_substring(cache, tmp_path):
    src = tmp_path / "t.c"
    src.write_text("int f(void) { return 3; }\n")
    command = ["cc", "-shared", "-fPIC", str(src)]
    key = b"occ " + " ".join(command).encode()
    assert build_key(key, command) == build_key(key, ["cc", "-shared", "-fPIC", str(src)])
    lib = cached_build("t.so", key, command)
    assert lib.is_file() and (lib.stat().st_mode & 0o777) == 0o700


def test_the_real_kernel_build_is_shared_between_checkouts(cache, tmp_path, monkeypatch):
    from motionparallax.accel import kernel

    cc, log = counting_compiler(tmp_path)
    libs = []
    for src in two_checkouts(tmp_path):
        monkeypatch.setattr(kernel, "SOURCE", src)
        libs.append(kernel._compile(str(cc)))
    assert libs[0] == libs[1] and compiles(log) in (1, 2)  # 2: -march=native refused, then the portable build


BUILDER = """
import importlib.util, sys
spec = importlib.util.spec_from_file_location("build_cache", sys.argv[1])
bc = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bc)
source = open(sys.argv[3], "rb").read()
command = [sys.argv[2], "-O1", "-shared", "-fPIC", "-Wno-psabi", sys.argv[3], "-lpthread", "-lm"]
print(bc.cached_build("mp-kernel.so", source + " ".join(command).encode(), command))
"""


def start_builders(n, cc, source, env):
    """``n`` processes that build the same library (build_cache loaded by itself: no torch import)."""
    return [
        subprocess.Popen(
            [sys.executable, "-c", BUILDER, build_cache.__file__, str(cc), str(source)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(n)
    ]


def test_parallel_builds_compile_once(cache, tmp_path):
    cc, log = counting_compiler(tmp_path)
    env = {**os.environ, "MP_TEST_CC_SLEEP": "1"}  # a slow compile: the other processes arrive meanwhile
    procs = start_builders(4, cc, KERNEL, env)
    results = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, [err for _, err in results]
    assert len({out.strip() for out, _ in results}) == 1
    assert compiles(log) == 1
    import ctypes

    lib = ctypes.CDLL(results[0][0].strip())
    assert hasattr(lib, "mp_encode")


def test_a_killed_build_leaves_no_library(cache, tmp_path):
    cc, log = counting_compiler(tmp_path)
    (proc,) = start_builders(1, cc, KERNEL, {**os.environ, "MP_TEST_CC_SLEEP": "30"})
    deadline = time.monotonic() + 60
    done = log.with_name(log.name + ".done")
    while not done.exists() and time.monotonic() < deadline:  # compiled into the temp file, not yet renamed
        time.sleep(0.05)
    assert compiles(log) == 1 and done.exists()
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    # the wrapper's sleep outlives its parent; it must not be able to finish the library either
    for pid in log.read_text().split():
        try:
            os.kill(int(pid), signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert not [p for p in cache.iterdir() if not p.name.startswith(".")]  # nothing under a library's name
    assert len(list(cache.glob("*.tmp"))) == 1  # the killed build's output, never renamed into place
    lib = cached_build("mp-kernel.so", *kernel_build(cc, KERNEL))  # the same entry, no sleep: built now
    assert lib.is_file() and compiles(log) == 2
    assert not list(cache.glob("*.tmp"))  # the killed build's temp file went with the next build of that entry


def test_a_failed_build_says_why_and_leaves_nothing(cache, tmp_path):
    src = tmp_path / "bad.c"
    src.write_text("int f(void) { return }\n")
    with pytest.raises(BuildError, match="compiling bad.so failed"):
        cached_build("bad.so", src.read_bytes(), [CC, "-shared", "-fPIC", str(src)])
    assert not [p for p in cache.iterdir() if not p.name.endswith(".lock")]


def test_the_native_step_builds_without_openmp_where_the_compiler_has_none(cache, tmp_path):
    """A C++ compiler that refuses ``-fopenmp`` gets the serial build (ATen's parallel_for on one thread, the C
    kernel's jobs on threads of their own), and that library loads and runs."""
    from motionparallax.accel import operators

    cxx = shutil.which("c++") or shutil.which("g++")
    if cxx is None:
        pytest.skip("no C++ compiler")
    wrapper = tmp_path / "cxx-no-openmp"
    wrapper.write_text(f"""#!/bin/sh
case " $* " in *" -fopenmp "*) echo "unsupported option -fopenmp" >&2; exit 1;; esac
exec {cxx} "$@"
""")
    wrapper.chmod(0o755)
    lib = operators._compile(str(wrapper))
    assert Path(lib).name.startswith(("mp-step-serial.so-", "mp-step-serial-portable.so-"))
    probe = (
        "import sys, torch; torch.ops.load_library(sys.argv[1]); "
        "p = torch.ops.motionparallax.profile(False); print(p.numel())"
    )
    out = subprocess.run([sys.executable, "-c", probe, lib], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
