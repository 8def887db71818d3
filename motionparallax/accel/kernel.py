"""The native matching-pursuit kernel (``csrc/matching_pursuit.c``): compiled on first use, loaded by ctypes.

The pick loop of matching pursuit is the training's hot path.  Written with whole-tensor torch ops it
streams the ``(M, N)`` correlations through memory about six times per pick; the C kernel keeps each
row in L1 for all ``k`` picks and fuses the Gram update with the next argmax (``scripts/bench.py``
measures both).  It is compiled once per source version, compiler and CPU with the system's C compiler
(``cc``/``gcc``/``clang``, ``-O3 -march=native``) into a private per-user cache (:mod:`.build_cache`).  Where no
compiler is found or the build fails, :func:`load` warns once and :func:`unavailable_reason` says why; the
accelerated modules (:mod:`.modules`) then run the reference torch ops.  ``MOTIONPARALLAX_NATIVE=0`` in the
environment turns the kernel off for the whole process, silently; ``coder.backend=torch`` builds the
reference modules (:mod:`motionparallax.accel`).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
import shutil
import warnings
from pathlib import Path
from typing import NamedTuple

import torch

from motionparallax.accel.build_cache import BuildError, cached_build

SOURCE = Path(__file__).resolve().parent / "csrc" / "matching_pursuit.c"
FLAGS = ["-O3", "-march=native", "-shared", "-fPIC", "-Wno-psabi"]

_lib: ctypes.CDLL | None = None
_error: str | None = None


def _cpu_signature() -> bytes:
    """What ``-march=native`` depends on: the machine, its CPU model and feature flags."""
    sig = platform.machine().encode()
    try:
        seen = set()
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key = line.split(":", 1)[0].strip()
            if key in ("flags", "Features", "model name", "CPU part") and key not in seen:
                seen.add(key)
                sig += line.encode()
    except OSError:
        pass
    return sig


def _compile(cc: str) -> Path:
    """Build the kernel (cached by source, compiler and CPU); ``-march=native`` first, plain ``-O3`` if refused."""
    key = SOURCE.read_bytes() + " ".join([cc, *FLAGS]).encode() + _cpu_signature()
    try:
        return cached_build("mp-kernel.so", key, [cc, *FLAGS, str(SOURCE), "-lpthread", "-lm"])
    except BuildError:
        portable = [f for f in FLAGS if f != "-march=native"]
        return cached_build("mp-kernel-portable.so", key, [cc, *portable, str(SOURCE), "-lpthread", "-lm"])


def find_compiler(env_var: str, names: tuple[str, ...]) -> str | None:
    """The compiler ``$env_var`` names, else the first of ``names`` on the PATH (None if none)."""
    return os.environ.get(env_var) or next((p for p in map(shutil.which, names) if p), None)


def turned_off() -> bool:
    """``MOTIONPARALLAX_NATIVE=0``: the kernel and the native step are off for the whole process."""
    return os.environ.get("MOTIONPARALLAX_NATIVE", "1") == "0"


_warned: set[str] = set()


def warn_unavailable(part: str, reason: str, cost: str) -> None:
    """One warning a process for ``part`` (what could not be built, why, and what runs instead at what cost);
    none when ``MOTIONPARALLAX_NATIVE=0`` turned it off on purpose."""
    if part in _warned or turned_off():
        return
    _warned.add(part)
    warnings.warn(f"{part} could not be built ({reason}); {cost}", RuntimeWarning, stacklevel=3)


def load() -> ctypes.CDLL | None:
    """The compiled kernel, or None (then :func:`unavailable_reason` says why, and a warning said so once);
    built at most once a process."""
    global _lib, _error
    if _lib is not None or _error is not None:
        return _lib
    if turned_off():
        _error = "MOTIONPARALLAX_NATIVE=0 turns it off"
        return None
    cc = find_compiler("CC", ("cc", "gcc", "clang"))
    try:
        if cc is None:
            raise BuildError("no C compiler found (install gcc, or set CC)")
        lib = ctypes.CDLL(str(_compile(cc)))
    except (OSError, BuildError) as e:
        _error = str(e)
        warn_unavailable(
            "the native matching-pursuit kernel",
            _error,
            "matching pursuit, the retina's patches and the crops run as torch ops, several times "
            "slower on the CPU (install a C compiler, or set CC)",
        )
        return None
    p, i, L = ctypes.c_void_p, ctypes.c_int, ctypes.c_long
    lib.mp_encode.argtypes = [p] * 9 + [L, L, i, i, i, i]
    lib.mp_encode.restype = i
    lib.mp_gradient.argtypes = [p] * 7 + [L, i, i, i, ctypes.c_float, i]
    lib.mp_gradient.restype = i
    lib.mp_step_atoms.argtypes = [p, p, i, i, ctypes.c_float, ctypes.c_float, p]
    lib.mp_step_atoms.restype = i
    lib.mp_gram_rows.argtypes = [p, p, p, i, i]
    lib.mp_gram_rows.restype = None
    lib.mp_patches.argtypes = [p, p, L, i, i, i, ctypes.c_float, i]
    lib.mp_patches.restype = i
    lib.mp_crop.argtypes = [p] * 6 + [L, L, L, L, i, i]
    lib.mp_crop.restype = i
    lib.mp_crop_scaled.argtypes = [p] * 6 + [ctypes.c_float, ctypes.c_float, p, L, L, L, L, i, i]
    lib.mp_crop_scaled.restype = i
    _lib = lib
    return _lib


def unavailable_reason() -> str | None:
    load()
    return _error


MAX_DIM = 4096  # the kernel keeps a row's residual (D floats) on its stack
MAX_VIEW = 1024  # the scaled crop keeps a view's sample positions on its stack (MAX_VIEW in the C source)


def supports(x: torch.Tensor, dictionary: torch.Tensor) -> bool:
    """Whether the kernel can take these tensors: float32 on the CPU, rows of at most :data:`MAX_DIM`
    (anything else uses the torch loop)."""
    return (
        x.device.type == "cpu"
        and dictionary.device.type == "cpu"
        and x.dtype == torch.float32
        and dictionary.dtype == torch.float32
        and not x.requires_grad
        and x.shape[-1] <= MAX_DIM
    )


class NativeCode(NamedTuple):
    """What :func:`encode` returns for ``M`` rows of ``x`` in groups of ``P`` (``G = M / P`` groups, ``N`` atoms)."""

    x: torch.Tensor  # (M, D) the signals (kept: the gradient recomputes residuals from them)
    dictionary: torch.Tensor  # (N, D) the atoms the code was made with (the coder's own tensor, not a copy)
    version: int  # the dictionary's in-place version counter when it coded: :meth:`check` refuses a changed one
    support: torch.Tensor  # (M, k) int32: each row's distinct picked atoms, −1 padded
    value: torch.Tensor  # (M, k) their summed coefficients, 0 padded
    signal_energy: torch.Tensor  # (M,) ‖x‖²
    residual_energy: torch.Tensor  # (M,) ‖r‖²
    pooled: torch.Tensor  # (G, N): Σ over each group's rows of the squared coefficients

    def check(self) -> None:
        """Raise if the atoms changed in place since they made this code (its residuals would be wrong)."""
        if self.dictionary._version != self.version:
            raise RuntimeError("the dictionary changed since it made this code; encode again before using it")

    def coefficients(self) -> torch.Tensor:
        """The ``(M, N)`` coefficient matrix (built on demand; training never needs it)."""
        out = self.value.new_zeros(self.value.shape[0], self.dictionary.shape[0])
        return out.scatter_add_(1, self.support.clamp_min(0).long(), self.value)

    def residual(self) -> torch.Tensor:
        """The ``(M, D)`` residual ``x − coefficients @ Φ`` (built on demand)."""
        self.check()
        return self.x - self.coefficients() @ self.dictionary


def _lib_or_raise() -> ctypes.CDLL:
    lib = load()
    if lib is None:
        raise RuntimeError(f"the native matching-pursuit kernel is unavailable: {_error}")
    return lib


CHUNK_ROWS = 2048  # rows whose correlations are computed and pursued together (≈ 2.4 MB for N = 288)


def encode(
    x: torch.Tensor,
    dictionary: torch.Tensor,
    k: int,
    gram: torch.Tensor,
    group: int,
    corr: torch.Tensor | None = None,
) -> NativeCode:
    """Matching pursuit of the ``(M, D)`` rows of ``x`` over ``(N, D)`` atoms, rows pooled in groups of ``group``.

    The correlations are GEMMs (torch), a chunk of rows at a time into one reused buffer that stays in
    cache; the ``k`` picks run in the C kernel, on as many threads as torch's intra-op pool has.  ``corr``:
    the ``(M, N)`` correlations ``x Φᵀ`` where the caller has them (no GEMM then; overwritten by the picks).
    """
    lib = _lib_or_raise()
    x, dictionary, gram = x.contiguous(), dictionary.contiguous(), gram.contiguous()
    m, d = x.shape
    n = dictionary.shape[0]
    if not (
        supports(x, dictionary)
        and dictionary.shape[1] == d
        and gram.shape == (n, n)
        and gram.dtype == torch.float32
        and gram.device.type == "cpu"
    ):
        raise ValueError(
            f"native.encode takes float32 CPU tensors x (M, D ≤ {MAX_DIM}), atoms (N, D) and their "
            f"Gram matrix (N, N); got {tuple(x.shape)}, {tuple(dictionary.shape)}, {tuple(gram.shape)}"
        )
    if group < 1 or m % group:
        raise ValueError(f"{m} rows do not split into groups of {group}")
    support = torch.empty(m, k, dtype=torch.int32)
    value = x.new_empty(m, k)
    xsq, rsq = x.new_empty(m), x.new_empty(m)
    pooled = x.new_empty(m // group, n)
    rows = max(group, CHUNK_ROWS // group * group)
    given = corr is not None
    if given:
        if corr.shape != (m, n) or corr.dtype != torch.float32 or corr.device.type != "cpu":
            raise ValueError(f"native.encode: corr must be float32 CPU ({m}, {n}); got {tuple(corr.shape)}")
        corr = corr.contiguous()
    else:
        corr = x.new_empty(min(rows, m), n)
    threads = torch.get_num_threads()
    for r0 in range(0, m, rows):
        r1 = min(m, r0 + rows)
        if given:
            c = corr[r0:r1]
        else:
            c = corr[: r1 - r0]
            torch.mm(x[r0:r1], dictionary.T, out=c)
        got = lib.mp_encode(
            c.data_ptr(),
            gram.data_ptr(),
            dictionary.data_ptr(),
            x[r0].data_ptr(),
            support[r0].data_ptr(),
            value[r0].data_ptr(),
            xsq[r0:].data_ptr(),
            rsq[r0:].data_ptr(),
            pooled[r0 // group].data_ptr(),
            r1 - r0,
            group,
            n,
            d,
            int(k),
            threads,
        )
        if got < 0:
            raise ValueError(f"the native kernel refused N={n}, D={d}, k={k}, group={group}: use coder.backend=torch")
    return NativeCode(x, dictionary, dictionary._version, support, value, xsq, rsq, pooled)


def gradient_sum(code: NativeCode, eps: float) -> torch.Tensor:
    """``Σ_m a_mᵀ r_m / (‖x_m‖² + eps)`` as an ``(N, D)`` tensor, from the supports (``k·D`` work a row;
    the residuals are recomputed with the atoms the code was made with)."""
    lib = _lib_or_raise()
    code.check()
    m, d = code.x.shape
    dictionary = code.dictionary
    n, k = dictionary.shape[0], code.support.shape[1]
    threads = max(1, min(torch.get_num_threads(), m // 256))  # as the kernel clamps it: 256 rows a thread at least
    grad = code.x.new_empty(n, d)
    scratch = code.x.new_empty(threads - 1, n, d)
    got = lib.mp_gradient(
        dictionary.data_ptr(),
        code.x.data_ptr(),
        code.support.data_ptr(),
        code.value.data_ptr(),
        code.signal_energy.data_ptr(),
        grad.data_ptr(),
        scratch.data_ptr(),
        m,
        n,
        d,
        k,
        float(eps),
        threads,
    )
    if got < 0:
        raise ValueError(f"the native kernel refused D={d}: use coder.backend=torch")
    return grad


def step_atoms(dictionary: torch.Tensor, grad: torch.Tensor, scale: float, eps: float) -> torch.Tensor:
    """In place: ``Φ ← Φ + scale·grad``, then every atom divided by ``max(‖atom‖, eps)`` (one pass); atoms
    whose gradient row is all zero (picked by no code) are left exactly as they are.  Returns the indices
    of the atoms that moved (int32), for :func:`refresh_gram`."""
    lib = _lib_or_raise()
    if not (
        dictionary.is_contiguous()
        and grad.is_contiguous()
        and dictionary.shape == grad.shape
        and dictionary.dtype == grad.dtype == torch.float32
        and dictionary.device.type == "cpu"
    ):
        raise ValueError(
            f"native.step_atoms takes contiguous float32 CPU tensors of one shape, got "
            f"{tuple(dictionary.shape)} and {tuple(grad.shape)}"
        )
    n, d = dictionary.shape
    changed = torch.empty(n, dtype=torch.int32)
    moved = lib.mp_step_atoms(
        dictionary.data_ptr(), grad.data_ptr(), n, d, float(scale), float(eps), changed.data_ptr()
    )
    torch.autograd.graph.increment_version(dictionary)  # the C write is in place: codes made before see it
    return changed[:moved]


def refresh_gram(dictionary: torch.Tensor, gram: torch.Tensor, changed: torch.Tensor) -> None:
    """``gram ← ΦΦᵀ`` in place after the atoms ``changed`` moved: their rows and columns only when they are
    fewer than 3/4 of the atoms (the other entries are still exact), else one GEMM."""
    n = dictionary.shape[0]
    c = changed.numel()
    if c == 0:
        return
    if 4 * c >= 3 * n:
        torch.mm(dictionary, dictionary.T, out=gram)
        return
    if not (
        gram.is_contiguous() and gram.shape == (n, n) and gram.dtype == torch.float32 and changed.dtype == torch.int32
    ):
        raise ValueError("native.refresh_gram takes a contiguous float32 (N, N) Gram matrix and int32 indices")
    rows = dictionary.index_select(0, changed) @ dictionary.T
    _lib_or_raise().mp_gram_rows(gram.data_ptr(), rows.data_ptr(), changed.data_ptr(), c, n)


def binocular_patches(reduced: torch.Tensor, patch: int, stride: int, eps: float) -> torch.Tensor:
    """``(2B, R, R)`` reduced views (B left, then B right) → ``(B, P, 2·patch²)`` patch vectors, each eye's
    half shifted to zero mean and scaled to unit norm (the retina's last step, in one pass)."""
    lib = _lib_or_raise()
    reduced = reduced.contiguous()
    v, r, _ = reduced.shape
    if r < patch or stride < 1 or v % 2:
        raise ValueError(f"cannot cut {patch} px patches at stride {stride} from {tuple(reduced.shape)} views")
    per_side = (r - patch) // stride + 1
    out = reduced.new_empty(v // 2, per_side * per_side, 2 * patch * patch)
    lib.mp_patches(reduced.data_ptr(), out.data_ptr(), v // 2, r, patch, stride, float(eps), torch.get_num_threads())
    return out


def crop(
    images: torch.Tensor,
    index: torch.Tensor,
    col: torch.Tensor,
    row: torch.Tensor,
    frac: torch.Tensor,
    size: int,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """``(V, size, size)`` windows of the ``(n, H, W)`` bank at whole-pixel ``col``/``row`` (long, ``(V,)``),
    interpolated towards the next column by ``frac``, written into ``out`` when given (a reused buffer);
    raises IndexError when a window leaves the bank."""
    lib = _lib_or_raise()
    n, h, w = images.shape
    index, col, row = (t.reshape(-1).to(torch.int64).contiguous() for t in (index, col, row))
    frac = frac.reshape(-1).to(torch.float32).contiguous()
    v = index.numel()
    images = images.contiguous()
    if out is None or out.shape != (v, size, size) or out.dtype != torch.float32 or not out.is_contiguous():
        out = images.new_empty(v, size, size)
    if (
        lib.mp_crop(
            images.data_ptr(),
            index.data_ptr(),
            col.data_ptr(),
            row.data_ptr(),
            frac.data_ptr(),
            out.data_ptr(),
            v,
            n,
            h,
            w,
            int(size),
            torch.get_num_threads(),
        )
        < 0
    ):
        raise IndexError(f"a {size} px view leaves the {n} × {h} × {w} image bank")
    return out


def crop_scaled(
    images: torch.Tensor,
    index: torch.Tensor,
    cx: torch.Tensor,
    cy: torch.Tensor,
    scale: torch.Tensor,
    about: tuple[float, float],
    size: int,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """``(V, size, size)`` windows of the ``(n, H, W)`` bank centred at ``(cx, cy)`` (float, ``(V,)``) and scaled by
    ``scale`` about ``about`` (bilinear; samples outside an image read its border): what
    :func:`~motionparallax.sources.image_bank.crop_scaled_views` makes, to float rounding; written into ``out``
    when given (a reused buffer).  Raises IndexError for an index outside the bank."""
    lib = _lib_or_raise()
    n, h, w = images.shape
    index = index.reshape(-1).to(torch.int64).contiguous()
    cx, cy, scale = (t.reshape(-1).to(torch.float32).contiguous() for t in (cx, cy, scale))
    v = index.numel()
    if not cx.numel() == cy.numel() == scale.numel() == v:
        raise ValueError(f"{v} views need {v} centres and scales, not {cx.numel()}, {cy.numel()} and {scale.numel()}")
    images = images.contiguous()
    if out is None or out.shape != (v, size, size) or out.dtype != torch.float32 or not out.is_contiguous():
        out = images.new_empty(v, size, size)
    got = lib.mp_crop_scaled(
        images.data_ptr(),
        index.data_ptr(),
        cx.data_ptr(),
        cy.data_ptr(),
        scale.data_ptr(),
        None,
        float(about[0]),
        float(about[1]),
        out.data_ptr(),
        v,
        n,
        h,
        w,
        int(size),
        torch.get_num_threads(),
    )
    if got < 0:
        raise IndexError(f"an image index lies outside the {n} × {h} × {w} bank, or {size} px views are too large")
    return out


def tune_allocator() -> bool:
    """Keep freed blocks of up to 32 MB in glibc's heap instead of returning them to the OS, so that the
    training step's large temporaries are not page-faulted in afresh every step (measured: a 34 MB
    tensor costs 8.5 ms to allocate and fill fresh, 1.3 ms reused).  Process-wide; a no-op off glibc."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(-3, 32 << 20) and libc.mallopt(-1, 1 << 30))  # M_MMAP_THRESHOLD, M_TRIM_THRESHOLD
    except (OSError, AttributeError):
        return False
