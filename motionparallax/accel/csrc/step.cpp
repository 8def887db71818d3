// The training step's hot path as torch operators (motionparallax, MIT licence): one call codes a batch of
// views at every scale (retina → matching pursuit → the dictionary's learning step), one call samples the
// Gibbs policy, one applies the natural actor-critic recurrences, one folds pooled activity into the
// feature statistics.  The same arithmetic as the Python modules (coder.py, retina.py, features.py,
// nac.py), which stay the reference: tests/test_native_step.py compares the two.  The GEMMs and the
// policy's random draw are ATen's (torch's own BLAS and default generator, so the draws are the ones
// torch.distributions.Categorical makes); the rest is the C kernel of matching_pursuit.c (linked into this
// library) or plain loops over a few hundred floats, which cost less than dispatching a tensor op.
// Registered as torch.ops.motionparallax.*; motionparallax/native_step.py builds, loads and calls it.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <pthread.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <exception>
#include <functional>
#include <mutex>
#include <optional>
#include <thread>
#include <vector>

extern "C" {
int mp_encode(float *corr, const float *gram, const float *dict, const float *x, int32_t *support, float *value,
              float *xsq, float *rsq, float *pooled, long M, long P, int N, int D, int K, int threads);
int mp_gradient(const float *dict, const float *x, const int32_t *support, const float *value, const float *xsq,
                float *grad, float *scratch, long M, int N, int D, int K, float eps, int threads);
int mp_step_atoms(float *dict, const float *grad, int N, int D, float scale, float eps, int32_t *changed);
int mp_learn_picked(float *dict, const float *x, const int32_t *support, const float *value, const float *xsq,
                    float *grad, uint8_t *mark, long M, int N, int D, int K, float eps, float scale, int32_t *changed);
void mp_gram_rows(float *gram, const float *rows, const int32_t *idx, int C, int N);
int mp_patches(const float *img, float *out, long B, int R, int p, int stride, float eps, int threads);
int mp_crop(const float *bank, const int64_t *index, const int64_t *col, const int64_t *row, const float *frac,
            float *out, long V, long n, long H, long Wd, int size, int threads);
int mp_crop_scaled(const float *bank, const int64_t *index, const float *cx, const float *cy, const float *scale,
                   const uint8_t *flip, float ax, float ay, float *out, long V, long n, long H, long Wd, int size,
                   int threads);
}

typedef void (*mp_runner_t)(void *(*fn)(void *), void *jobs, size_t size, int threads);
extern "C" void mp_set_runner(mp_runner_t r);

extern "C" int MKL_Set_Num_Threads_Local(int) __attribute__((weak));  // MKL's C entry, where torch has it
extern "C" void omp_set_num_threads(int) __attribute__((weak));

namespace {

// One helper thread for the scales that run beside the caller's (code_views with two threads and few
// eyes).  It spins for a while after each job, so that the next step's job starts without a wake-up (a
// sleeping thread takes tens of µs to wake, a tenth of a step), then sleeps until there is work.  Its
// GEMMs run on one thread (MKL's thread-local setting), as the scale's kernels do.
class Helper {
  public:
    static Helper *get() {
        static std::once_flag once;
        std::call_once(once, [] { pthread_atfork(nullptr, nullptr, [] { instance_ = nullptr; }); });
        static std::mutex making;
        std::lock_guard<std::mutex> lock(making);
        if (!instance_) instance_ = new Helper();  // never destroyed: it lives as long as the process
        return instance_;
    }
    std::mutex busy;  // held by the caller that is using the helper
    void post(std::function<void()> fn) {
        fn_ = std::move(fn);
        err_ = nullptr;
        {
            std::lock_guard<std::mutex> lock(m_);
            state_.store(1, std::memory_order_release);
        }
        cv_.notify_one();
    }
    bool done() const { return state_.load(std::memory_order_acquire) == 2; }  // the posted job has finished
    void wait() {
        while (state_.load(std::memory_order_acquire) != 2) std::this_thread::yield();
        state_.store(0, std::memory_order_relaxed);
        if (err_) std::rethrow_exception(err_);
    }

  private:
    Helper() { std::thread([this] { loop(); }).detach(); }
    static void pause() {
#if defined(__x86_64__) || defined(__i386__)
        __builtin_ia32_pause();  // a spinning core's hint: gentler on a sibling hyperthread and on power
#endif
    }
    void loop() {
        if (MKL_Set_Num_Threads_Local) MKL_Set_Num_Threads_Local(1);
        if (omp_set_num_threads) omp_set_num_threads(1);
        for (;;) {
            const auto t0 = std::chrono::steady_clock::now();
            while (state_.load(std::memory_order_acquire) != 1) {
                if (std::chrono::steady_clock::now() - t0 > std::chrono::milliseconds(3)) {
                    std::unique_lock<std::mutex> lock(m_);
                    cv_.wait(lock, [this] { return state_.load(std::memory_order_acquire) == 1; });
                }
                pause();
            }
            if (MKL_Set_Num_Threads_Local) MKL_Set_Num_Threads_Local(1);  // again: ATen's lazy init may reset it
            try {
                fn_();
            } catch (...) {
                err_ = std::current_exception();
            }
            fn_ = nullptr;  // it refers to the caller's frame
            state_.store(2, std::memory_order_release);
        }
    }
    static inline Helper *instance_ = nullptr;
    std::atomic<int> state_{0};  // 0 idle, 1 a job posted, 2 done
    std::function<void()> fn_;
    std::exception_ptr err_;
    std::mutex m_;
    std::condition_variable cv_;
};

// ---- where the time goes (scripts/bench.py --profile) ----
// Off unless the profile operator turns it on; then each part reads the clock on entry and exit (~20 ns a
// read, ~15 parts a step) and adds its nanoseconds to its counter.  The parts of scales that run side by
// side on the helper add up to more than the wall time: they are thread time.  kOps is the wall time of
// the top-level operator calls (the rest of a training step is Python).  In the order of operators.PROFILE_PARTS.
enum Part { kCrop, kPyramid, kPatches, kCorrelations, kPicks, kLearn, kGram, kAgent, kOps, kParts };
std::atomic<bool> g_timing{false};
std::atomic<int64_t> g_ns[kParts];
thread_local int g_depth[kParts];

// A part's time on this thread; a span inside a span of the same part (an operator that calls another, a
// function called from two places) adds nothing, so no time is counted twice.
struct Span {
    const int part;
    const bool on;
    std::chrono::steady_clock::time_point t0;
    explicit Span(int p) : part(p), on(g_depth[p]++ == 0 && g_timing.load(std::memory_order_relaxed)) {
        if (on) t0 = std::chrono::steady_clock::now();
    }
    ~Span() {
        --g_depth[part];
        if (on)
            g_ns[part].fetch_add(
                std::chrono::duration_cast<std::chrono::nanoseconds>(std::chrono::steady_clock::now() - t0).count(),
                std::memory_order_relaxed);
    }
};

// profile(on): the seconds each part took since the last call (float64, kParts), and timing on or off.
at::Tensor profile(bool on) {
    at::Tensor out = at::empty({kParts}, at::TensorOptions().dtype(at::kDouble));
    double *o = out.data_ptr<double>();
    for (int i = 0; i < kParts; ++i) o[i] = static_cast<double>(g_ns[i].exchange(0)) * 1e-9;
    g_timing.store(on);
    return out;
}

constexpr double kEps = 1e-8;  // coder.py / retina.py _EPS
constexpr int64_t kChunkRows = 2048;  // native.CHUNK_ROWS

void check_f32(const at::Tensor &t, const char *what) {
    TORCH_CHECK(t.device().is_cpu() && t.scalar_type() == at::kFloat && t.is_contiguous(), what,
                " must be a contiguous float32 CPU tensor");
}

// reduced[v] = A · window[v] · Aᵀ for the (w × w) windows at (off, off) of the (S × S) views, A (r × w): the
// whole Gaussian pyramid of retina.py (pyramid_matrix).  A is banded (each row's taps span a few dozen
// columns at most), so only each row's non-zero span is visited; tmp holds one view's A · window (r × w).
void pyramid(const float *views, const float *A, float *reduced, int64_t V, int64_t S, int64_t off, int64_t w,
             int64_t r, float *tmp) {
    std::vector<int64_t> lo(r), hi(r);
    for (int64_t i = 0; i < r; ++i) {
        int64_t a = 0, b = w;
        while (a < w && A[i * w + a] == 0.0f) ++a;
        while (b > a && A[i * w + b - 1] == 0.0f) --b;
        lo[i] = a;
        hi[i] = b;
    }
    for (int64_t v = 0; v < V; ++v) {
        const float *win = views + v * S * S + off * S + off;
        for (int64_t i = 0; i < r; ++i) {  // tmp = A · window, a row of window at a time (contiguous)
            float *t = tmp + i * w;
            for (int64_t x = 0; x < w; ++x) t[x] = 0.0f;
            for (int64_t y = lo[i]; y < hi[i]; ++y) {
                const float a = A[i * w + y];
                const float *src = win + y * S;
                for (int64_t x = 0; x < w; ++x) t[x] += a * src[x];
            }
        }
        float *out = reduced + v * r * r;
        for (int64_t i = 0; i < r; ++i)  // reduced = tmp · Aᵀ
            for (int64_t j = 0; j < r; ++j) {
                float acc = 0.0f;
                for (int64_t x = lo[j]; x < hi[j]; ++x) acc += tmp[i * w + x] * A[j * w + x];
                out[i * r + j] = acc;
            }
    }
}

// Scratch tensors kept from call to call (the step's working set stays where the caches have it).
struct Workspace {
    std::vector<at::Tensor> slots;
    at::Tensor get(size_t i, at::IntArrayRef shape, const at::TensorOptions &opts) {
        if (slots.size() <= i) slots.resize(i + 1);
        at::Tensor &t = slots[i];
        if (!t.defined() || t.sizes() != shape || t.dtype() != opts.dtype()) t = at::empty(shape, opts);
        return t;
    }
};

// Refresh G = ΦΦᵀ after the atoms in changed[0..n) moved: only their rows and columns when they are few.
void refresh_gram(const at::Tensor &dict, const at::Tensor &gram, const at::Tensor &changed, int n, Workspace &ws) {
    const int64_t N = dict.size(0);
    if (n == 0) return;
    if (n * 4 >= N * 3) {  // most atoms moved: one GEMM of all of them is cheaper than gathering
        at::mm_out(const_cast<at::Tensor &>(gram), dict, dict.t());
        return;
    }
    at::Tensor idx = changed.narrow(0, 0, n);
    at::Tensor picked = ws.get(12, {N, dict.size(1)}, dict.options()).narrow(0, 0, n);
    at::index_select_out(picked, dict, 0, idx);
    at::Tensor rows = ws.get(13, {N, N}, dict.options()).narrow(0, 0, n);
    at::mm_out(rows, picked, dict.t());  // (n, N)
    mp_gram_rows(gram.data_ptr<float>(), rows.data_ptr<float>(), idx.data_ptr<int32_t>(), n, static_cast<int>(N));
}

// reduced[v] = A · window[v] · Aᵀ, the whole pyramid of the (w × w) window at (off, off) of each of the V (S × S)
// views, on `threads` threads.  The banded pass (the views split over the threads where there are several) visits
// only each row's taps: 1 a row at full resolution, 5 at one level down, 27 at three (128 px → 16).  Its inner loops
// are plain C, so retina.reduce's two batched GEMMs on every thread win where the band is wide and the batch
// large: the three-scale pyramid measured 58 (dense) against 78 µs an agent-step (banded) at B = 1024 on two
// threads, and 126 against 70 at B = 16 (bench --profile).  So: banded up to 128 views (64 eyes), and above for the
// narrow scales (fewer than 8 columns a row: one or two levels); dense for the wide ones there.
void reduce_views(const at::Tensor &views, const at::Tensor &A, int64_t off, int64_t w, int threads,
                  at::Tensor &reduced) {
    const int64_t V = views.size(0), S = views.size(1), r = A.size(0);
    if (V <= 128 || w < 8 * r) {
        const float *vp = views.data_ptr<float>(), *ap = A.data_ptr<float>();
        float *rp = reduced.data_ptr<float>();
        if (threads > 1 && V >= 8) {
            at::parallel_for(0, V, 1, [&](int64_t v0, int64_t v1) {
                std::vector<float> tmp(static_cast<size_t>(r * w));
                pyramid(vp + v0 * S * S, ap, rp + v0 * r * r, v1 - v0, S, off, w, r, tmp.data());
            });
        } else {
            static thread_local std::vector<float> tmp;  // one view's A · window, kept from call to call
            tmp.resize(static_cast<size_t>(r * w));
            pyramid(vp, ap, rp, V, S, off, w, r, tmp.data());
        }
        return;
    }
    at::Tensor win = views.narrow(1, off, w).narrow(2, off, w);
    reduced.copy_(at::matmul(at::matmul(A, win), A.t()));
}

// views (2B, S, S): B left views then B right views.  Per scale s: window windows[s] (centred), pyramid
// pyramids[s] (r × window), patches of `patch` px at strides[s]; atoms dicts[s] (N, D) with Gram grams[s].
// With learn, every scale's dictionary takes one step of size lrs[s] (coder.lr) on eq. 2.3 and its Gram
// rows are refreshed.  Returns pooled activity (B, N·scales) concatenated (or (B, N) summed) and the
// reconstruction error per scale (B, scales).
std::tuple<at::Tensor, at::Tensor> code_views(const at::Tensor &views, at::TensorList pyramids, at::TensorList dicts,
                                              at::TensorList grams, at::IntArrayRef windows, at::IntArrayRef strides,
                                              int64_t patch, int64_t k, at::ArrayRef<double> lrs, bool learn,
                                              bool concat) {
    Span op(kOps);
    check_f32(views, "views");
    TORCH_CHECK(views.dim() == 3 && views.size(0) % 2 == 0 && views.size(1) == views.size(2),
                "views must be (2B, S, S)");
    const int64_t n_scales = static_cast<int64_t>(dicts.size());
    TORCH_CHECK(n_scales >= 1 && static_cast<int64_t>(pyramids.size()) == n_scales &&
                    static_cast<int64_t>(grams.size()) == n_scales && static_cast<int64_t>(windows.size()) == n_scales &&
                    static_cast<int64_t>(strides.size()) == n_scales && static_cast<int64_t>(lrs.size()) == n_scales,
                "one pyramid, dictionary, Gram matrix, window, stride and lr per scale");
    const int64_t B = views.size(0) / 2, S = views.size(1);
    const int64_t N = dicts[0].size(0);
    const int threads = at::get_num_threads();
    at::Tensor pooled = at::zeros({B, concat ? N * n_scales : N}, views.options());
    at::Tensor errors = at::empty({B, n_scales}, views.options());
    float *pool_out = pooled.data_ptr<float>(), *err_out = errors.data_ptr<float>();
    static thread_local std::vector<Workspace> caller_spaces;  // the calling thread's (not a worker's)
    std::vector<Workspace> &spaces = caller_spaces;
    if (static_cast<int64_t>(spaces.size()) < n_scales) spaces.resize(n_scales);
    // Two or more threads and few rows: scale 0 runs here and the others beside it on the helper thread
    // (each in its own core's cache; with three scales and learning, the last one's learning comes back here);
    // otherwise one after the other, each with every thread.
    const bool side_by_side = threads >= 2 && n_scales >= 2 && B <= 4;
    const int threads_in = side_by_side ? 1 : threads;
    // phases: kCode (pyramid, patches, correlations, picks, errors), kLearnPhase (the dictionary's step and its
    // Gram rows, from the codes kCode left in the scale's workspace), or both.
    constexpr int kCode = 1, kLearnPhase = 2, kWhole = kCode | kLearnPhase;
    auto code_scale = [&](int64_t s, int phases) {
        const int threads = threads_in;
        Workspace &ws = spaces[s];
        const at::Tensor &A = pyramids[s], &dict = dicts[s], &gram = grams[s];
        check_f32(A, "pyramid");
        check_f32(dict, "dictionary");
        check_f32(gram, "gram");
        const int64_t w = windows[s], r = A.size(0), D = dict.size(1);
        TORCH_CHECK(dict.size(0) == N && gram.size(0) == N && gram.size(1) == N && A.size(1) == w && w <= S &&
                        r >= patch && strides[s] >= 1 && D == 2 * patch * patch,
                    "scale sizes do not fit together");
        const int64_t off = (S - w) / 2;
        const int64_t per_side = (r - patch) / strides[s] + 1, P = per_side * per_side, M = B * P;
        at::Tensor x = ws.get(2, {M, D}, views.options());
        at::Tensor support = ws.get(4, {M, k}, views.options().dtype(at::kInt));
        at::Tensor value = ws.get(5, {M, k}, views.options());
        at::Tensor xsq = ws.get(6, {M}, views.options()), rsq = ws.get(7, {M}, views.options());
        const float *xs = xsq.data_ptr<float>(), *rs = rsq.data_ptr<float>();
        if (phases & kCode) {
            at::Tensor reduced = ws.get(0, {2 * B, r, r}, views.options());
            {
                Span time(kPyramid);
                reduce_views(views, A, off, w, threads, reduced);
            }
            {
                Span time(kPatches);
                mp_patches(reduced.data_ptr<float>(), x.data_ptr<float>(), B, static_cast<int>(r),
                           static_cast<int>(patch), static_cast<int>(strides[s]), static_cast<float>(kEps), threads);
            }
            // The correlations a chunk of whole eyes (≥ 2048 rows) at a time, into one buffer that stays in cache.
            const int64_t chunk = std::min(M, std::max<int64_t>(P, kChunkRows / P * P));
            at::Tensor corr = ws.get(3, {chunk, N}, views.options());
            at::Tensor pool = ws.get(8, {B, N}, views.options());
            int got = 1;
            for (int64_t r0 = 0; r0 < M && got > 0; r0 += chunk) {
                const int64_t rows = std::min(chunk, M - r0);
                at::Tensor c = corr.narrow(0, 0, rows);
                {
                    Span time(kCorrelations);
                    at::mm_out(c, x.narrow(0, r0, rows), dict.t());
                }
                Span time(kPicks);
                got = mp_encode(c.data_ptr<float>(), gram.data_ptr<float>(), dict.data_ptr<float>(),
                                x.data_ptr<float>() + r0 * D, support.data_ptr<int32_t>() + r0 * k,
                                value.data_ptr<float>() + r0 * k, xsq.data_ptr<float>() + r0, rsq.data_ptr<float>() + r0,
                                pool.data_ptr<float>() + (r0 / P) * N, rows, P, static_cast<int>(N), static_cast<int>(D),
                                static_cast<int>(k), threads);
            }
            TORCH_CHECK(got > 0, "the native kernel refused N=", N, ", D=", D, ", k=", k);
            for (int64_t b = 0; b < B; ++b) {  // eq. 2.3 per eye
                double e = 0.0;
                for (int64_t p = 0; p < P; ++p) e += rs[b * P + p] / (xs[b * P + p] + static_cast<float>(kEps));
                err_out[b * n_scales + s] = static_cast<float>(e / static_cast<double>(P));
            }
        }
        if (learn && (phases & kLearnPhase)) {
            std::optional<Span> time(std::in_place, kLearn);
            const int gt = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(threads, M / 256)));
            const float step = static_cast<float>(2.0 * lrs[s] / static_cast<double>(M));
            at::Tensor grad = ws.get(9, {N, D}, views.options());
            at::Tensor changed = ws.get(11, {N}, views.options().dtype(at::kInt));
            int n;
            if (gt == 1) {  // one thread: only the picked atoms' rows of the gradient are touched
                at::Tensor mark = ws.get(10, {N}, views.options().dtype(at::kByte));
                n = mp_learn_picked(dict.data_ptr<float>(), x.data_ptr<float>(), support.data_ptr<int32_t>(),
                                    value.data_ptr<float>(), xs, grad.data_ptr<float>(), mark.data_ptr<uint8_t>(), M,
                                    static_cast<int>(N), static_cast<int>(D), static_cast<int>(k),
                                    static_cast<float>(kEps), step, changed.data_ptr<int32_t>());
            } else {
                at::Tensor scratch = ws.get(14, {gt - 1, N, D}, views.options());
                mp_gradient(dict.data_ptr<float>(), x.data_ptr<float>(), support.data_ptr<int32_t>(),
                            value.data_ptr<float>(), xs, grad.data_ptr<float>(), scratch.data_ptr<float>(), M,
                            static_cast<int>(N), static_cast<int>(D), static_cast<int>(k), static_cast<float>(kEps), gt);
                n = mp_step_atoms(dict.data_ptr<float>(), grad.data_ptr<float>(), static_cast<int>(N),
                                  static_cast<int>(D), step, static_cast<float>(kEps), changed.data_ptr<int32_t>());
            }
            time.reset();
            Span gram_time(kGram);
            refresh_gram(dict, gram, changed, n, ws);
        }
    };
    Helper *helper = side_by_side ? Helper::get() : nullptr;
    std::unique_lock<std::mutex> using_helper;
    if (helper) using_helper = std::unique_lock<std::mutex>(helper->busy, std::try_to_lock);
    if (helper && using_helper.owns_lock()) {  // scale 0 here, the others on the helper
        // this thread's GEMMs on one thread too while the helper works (restored below)
        const int mkl_before = MKL_Set_Num_Threads_Local ? MKL_Set_Num_Threads_Local(1) : 0;
        // Three scales or more, learning: the helper codes the last scale first and then does the middle ones
        // whole, while this thread does scale 0 whole and then the last one's learning (its Gram rows are the
        // largest part at B = 1), so that each thread has about half of the work, not one scale against two.
        const bool split = learn && n_scales >= 3;
        std::atomic<bool> last_coded{false};
        helper->post([&] {
            if (split) {
                code_scale(n_scales - 1, kCode);
                last_coded.store(true, std::memory_order_release);
            }
            for (int64_t s = 1; s < (split ? n_scales - 1 : n_scales); ++s) code_scale(s, kWhole);
        });
        std::exception_ptr mine;
        try {
            code_scale(0, kWhole);
            if (split) {
                while (!last_coded.load(std::memory_order_acquire) && !helper->done()) std::this_thread::yield();
                if (last_coded.load(std::memory_order_acquire)) code_scale(n_scales - 1, kLearnPhase);
            }
        } catch (...) {
            mine = std::current_exception();
        }
        if (MKL_Set_Num_Threads_Local) MKL_Set_Num_Threads_Local(mkl_before);
        helper->wait();  // rethrows the helper's error (then the last scale was not coded, nor learnt here)
        if (mine) std::rethrow_exception(mine);
    } else {
        for (int64_t s = 0; s < n_scales; ++s) code_scale(s, kWhole);
    }
    for (int64_t s = 0; s < n_scales; ++s) {  // each scale's pooled activity into its place
        if (learn) dicts[s].unsafeGetTensorImpl()->bump_version();  // written in place: codes made before can tell
        const float *pl = spaces[s].slots[8].data_ptr<float>();
        for (int64_t b = 0; b < B; ++b) {
            float *dst = pool_out + b * pooled.size(1) + (concat ? s * N : 0);
            for (int64_t n = 0; n < N; ++n) dst[n] += pl[b * N + n];
        }
    }
    return {pooled, errors};
}

// The first views' part of a scale's coding, shared by their pairs: each of the U (S × S) views' reduced window
// into reduced (U, r, r) and its half of the correlations with the atoms' first halves, dict_first (N, D/2), into
// corr (U·P, N).  retina.monocular normalises each eye's half of a patch on its own, so the view's half is the same
// whatever second view it is paired with: its patches are cut beside itself (scratch `both` (2U, r, r), `x` (U·P, D)).
void first_view_part(const at::Tensor &first, const at::Tensor &A, int64_t off, int64_t w, const at::Tensor &dict_first,
                     int64_t patch, int64_t stride, int threads, at::Tensor &reduced, at::Tensor &both, at::Tensor &x,
                     at::Tensor &corr) {
    const int64_t U = first.size(0), r = A.size(0), half = dict_first.size(1);
    {
        Span time(kPyramid);
        reduce_views(first, A, off, w, threads, reduced);
        both.narrow(0, 0, U).copy_(reduced);
        both.narrow(0, U, U).copy_(reduced);
    }
    {
        Span time(kPatches);
        mp_patches(both.data_ptr<float>(), x.data_ptr<float>(), U, static_cast<int>(r), static_cast<int>(patch),
                   static_cast<int>(stride), static_cast<float>(kEps), threads);
    }
    Span time(kCorrelations);
    at::mm_out(corr, x.narrow(1, 0, half), dict_first.t());
}

// For code_shared's `prepared`: each of the U first views' reduced window (U, r, r) and its half of the correlations
// with the atoms (U·P, N), per scale (two tensors a scale).  A caller that codes the same first views against many
// second views over several calls (a fixation's actions) computes them once; they hold for these dictionaries only.
std::vector<at::Tensor> prepare_shared(const at::Tensor &first, at::TensorList pyramids, at::TensorList dicts,
                                       at::IntArrayRef windows, at::IntArrayRef strides, int64_t patch) {
    Span op(kOps);
    check_f32(first, "first views");
    TORCH_CHECK(first.dim() == 3 && first.size(1) == first.size(2), "first views must be (U, S, S)");
    const int64_t n_scales = static_cast<int64_t>(dicts.size());
    TORCH_CHECK(n_scales >= 1 && static_cast<int64_t>(pyramids.size()) == n_scales &&
                    static_cast<int64_t>(windows.size()) == n_scales && static_cast<int64_t>(strides.size()) == n_scales,
                "one pyramid, dictionary, window and stride per scale");
    const int64_t U = first.size(0), S = first.size(1);
    const int threads = at::get_num_threads();
    std::vector<at::Tensor> out;
    for (int64_t s = 0; s < n_scales; ++s) {
        const at::Tensor &A = pyramids[s], &dict = dicts[s];
        check_f32(A, "pyramid");
        check_f32(dict, "dictionary");
        const int64_t w = windows[s], r = A.size(0), D = dict.size(1), half = D / 2, N = dict.size(0);
        TORCH_CHECK(A.size(1) == w && w <= S && r >= patch && strides[s] >= 1 && D == 2 * patch * patch,
                    "scale sizes do not fit together");
        const int64_t P = ((r - patch) / strides[s] + 1) * ((r - patch) / strides[s] + 1);
        at::Tensor reduced = at::empty({U, r, r}, first.options()), corr = at::empty({U * P, N}, first.options());
        at::Tensor both = at::empty({2 * U, r, r}, first.options()), x = at::empty({U * P, D}, first.options());
        first_view_part(first, A, (S - w) / 2, w, dict.narrow(1, 0, half), patch, strides[s], threads, reduced, both,
                        x, corr);
        out.push_back(reduced);
        out.push_back(corr);
    }
    return out;
}

// Pairs that share their first views, coded as code_views codes them (no learning): pair m is first[which[m]]
// with second[m], `which` (M,) non-decreasing (each first view's pairs together: the error of one window of
// frame t at many eye states of frame t + 1).  retina.monocular normalises each eye's half of a patch on its
// own, so a patch's correlations with the atoms are the sum of its halves' with the atoms' halves: each first
// view's part (first_view_part: its pyramid and half of the correlations) is computed once for its pairs in a group
// of ~kChunkRows patches, or once for many calls (prepared, prepare_shared), not once a pair.  The
// sums of the two halves round differently from one GEMM over the whole patch (float32), so a pick on a
// near-tie can differ from code_views'.  Returns pooled activity (M, F) and errors per scale (M, scales).
std::tuple<at::Tensor, at::Tensor> code_shared(const at::Tensor &first, const at::Tensor &second,
                                               const at::Tensor &which, at::TensorList pyramids, at::TensorList dicts,
                                               at::TensorList grams, at::IntArrayRef windows, at::IntArrayRef strides,
                                               int64_t patch, int64_t k, at::ArrayRef<double> lrs, bool learn,
                                               bool concat, at::TensorList prepared) {
    Span op(kOps);
    check_f32(first, "first views");
    check_f32(second, "second views");
    TORCH_CHECK(!learn, "code_shared codes without learning");
    TORCH_CHECK(prepared.empty() || prepared.size() == 2 * dicts.size(),
                "prepared: prepare_shared's two tensors a scale, or none");
    TORCH_CHECK(first.dim() == 3 && second.dim() == 3 && first.size(1) == first.size(2) &&
                    second.size(1) == first.size(1) && second.size(2) == first.size(2),
                "first views (U, S, S) and second views (M, S, S) of one size");
    TORCH_CHECK(which.device().is_cpu() && which.scalar_type() == at::kLong && which.is_contiguous() &&
                    which.numel() == second.size(0),
                "which must be a contiguous int64 CPU tensor, one first view per second view");
    const int64_t U = first.size(0), M = second.size(0), S = first.size(1);
    const int64_t n_scales = static_cast<int64_t>(dicts.size());
    TORCH_CHECK(n_scales >= 1 && static_cast<int64_t>(pyramids.size()) == n_scales &&
                    static_cast<int64_t>(grams.size()) == n_scales && static_cast<int64_t>(windows.size()) == n_scales &&
                    static_cast<int64_t>(strides.size()) == n_scales,
                "one pyramid, dictionary, Gram matrix, window and stride per scale");
    const int64_t *wp = which.data_ptr<int64_t>();
    for (int64_t m = 0; m < M; ++m)
        TORCH_CHECK(wp[m] >= 0 && wp[m] < U && (m == 0 || wp[m] >= wp[m - 1]),
                    "which must be non-decreasing indices of the first views");
    const int64_t N = dicts[0].size(0);
    const int threads = at::get_num_threads();
    at::Tensor pooled = at::zeros({M, concat ? N * n_scales : N}, first.options());
    at::Tensor errors = at::empty({M, n_scales}, first.options());
    if (M == 0) return {pooled, errors};
    float *pool_out = pooled.data_ptr<float>(), *err_out = errors.data_ptr<float>();
    static thread_local Workspace ws;
    for (int64_t s = 0; s < n_scales; ++s) {
        const at::Tensor &A = pyramids[s], &dict = dicts[s], &gram = grams[s];
        check_f32(A, "pyramid");
        check_f32(dict, "dictionary");
        check_f32(gram, "gram");
        const int64_t w = windows[s], r = A.size(0), D = dict.size(1), half = D / 2;
        TORCH_CHECK(dict.size(0) == N && gram.size(0) == N && gram.size(1) == N && A.size(1) == w && w <= S &&
                        r >= patch && strides[s] >= 1 && D == 2 * patch * patch,
                    "scale sizes do not fit together");
        const int64_t off = (S - w) / 2;
        const int64_t P = ((r - patch) / strides[s] + 1) * ((r - patch) / strides[s] + 1);
        at::Tensor dict_first = dict.narrow(1, 0, half), dict_second = dict.narrow(1, half, half);
        // Groups of pairs of about kChunkRows patches each: their correlations stay in cache for the picks.
        const int64_t group = std::max<int64_t>(1, kChunkRows / P);
        const bool ready = !prepared.empty();
        if (ready) {
            check_f32(prepared[2 * s], "prepared reduced views");
            check_f32(prepared[2 * s + 1], "prepared correlations");
            TORCH_CHECK(prepared[2 * s].dim() == 3 && prepared[2 * s].size(0) == U && prepared[2 * s].size(1) == r &&
                            prepared[2 * s].size(2) == r &&
                            prepared[2 * s + 1].dim() == 2 && prepared[2 * s + 1].size(0) == U * P &&
                            prepared[2 * s + 1].size(1) == N,
                        "prepared does not fit these first views and scales: make it with prepare_shared");
        }
        // Buffers of a whole group (a group's pairs span at most as many first views), one set per scale, kept
        // from call to call: narrowed, never reallocated, within a call.
        const int64_t cap = group;  // a whole group's size, so that a short call does not reallocate
        std::vector<int64_t> uniq, slot(static_cast<size_t>(cap));
        const size_t base = static_cast<size_t>(s) * 12;
        at::Tensor pair_buf = ws.get(base + 0, {2 * cap, r, r}, first.options());
        at::Tensor reduced_buf = ws.get(base + 1, {cap, r, r}, first.options());
        at::Tensor both_buf = ws.get(base + 2, {2 * cap, r, r}, first.options());
        at::Tensor corr_first_buf = ws.get(base + 3, {cap * P, N}, first.options());
        at::Tensor x_first_buf = ws.get(base + 4, {cap * P, D}, first.options());
        at::Tensor x_buf = ws.get(base + 5, {cap * P, D}, first.options());
        at::Tensor corr_buf = ws.get(base + 6, {cap * P, N}, first.options());
        at::Tensor support_buf = ws.get(base + 7, {cap * P, k}, first.options().dtype(at::kInt));
        at::Tensor value_buf = ws.get(base + 8, {cap * P, k}, first.options());
        at::Tensor xsq_buf = ws.get(base + 9, {cap * P}, first.options());
        at::Tensor rsq_buf = ws.get(base + 10, {cap * P}, first.options());
        at::Tensor pool_buf = ws.get(base + 11, {cap, N}, first.options());
        for (int64_t m0 = 0; m0 < M; m0 += group) {
            const int64_t nm = std::min(group, M - m0);
            // The group's distinct first views (which is sorted: runs of one index), and each pair's among them.
            uniq.clear();
            for (int64_t m = 0; m < nm; ++m) {
                if (uniq.empty() || uniq.back() != wp[m0 + m]) uniq.push_back(wp[m0 + m]);
                slot[m] = static_cast<int64_t>(uniq.size()) - 1;
            }
            const int64_t nu = static_cast<int64_t>(uniq.size());
            at::Tensor pair = pair_buf.narrow(0, 0, 2 * nm);
            // The group's first views' part: prepared before the call (every first view's, by its own index), or
            // computed here once for the group's distinct first views (by their slot).
            at::Tensor reduced_first = ready ? prepared[2 * s] : reduced_buf.narrow(0, 0, nu);
            at::Tensor corr_first = ready ? prepared[2 * s + 1] : corr_first_buf.narrow(0, 0, nu * P);
            if (!ready) {
                const bool contiguous = uniq.back() - uniq.front() + 1 == nu;
                at::Tensor firsts = contiguous ? first.narrow(0, uniq.front(), nu)
                                               : first.index_select(0, at::tensor(uniq, which.options()));
                at::Tensor both = both_buf.narrow(0, 0, 2 * nu), x_first = x_first_buf.narrow(0, 0, nu * P);
                first_view_part(firsts, A, off, w, dict_first, patch, strides[s], threads, reduced_first, both, x_first,
                                corr_first);
            }
            {
                Span time(kPyramid);
                at::Tensor rs = pair.narrow(0, nm, nm);
                reduce_views(second.narrow(0, m0, nm), A, off, w, threads, rs);
            }
            // A pair's first view among reduced_first and corr_first: its slot in the group, or (prepared) its index.
            auto row_of = [&](int64_t m) { return ready ? uniq[slot[m]] : slot[m]; };
            // Each pair's patches: its first view's reduced window beside its second view's.
            {
                const float *rf = reduced_first.data_ptr<float>();
                float *dst = pair.data_ptr<float>();
                for (int64_t m = 0; m < nm; ++m)
                    std::copy(rf + row_of(m) * r * r, rf + (row_of(m) + 1) * r * r, dst + m * r * r);
            }
            at::Tensor x = x_buf.narrow(0, 0, nm * P);
            {
                Span time(kPatches);
                mp_patches(pair.data_ptr<float>(), x.data_ptr<float>(), nm, static_cast<int>(r),
                           static_cast<int>(patch), static_cast<int>(strides[s]), static_cast<float>(kEps), threads);
            }
            at::Tensor corr = corr_buf.narrow(0, 0, nm * P);
            {
                Span time(kCorrelations);
                at::mm_out(corr, x.narrow(1, half, half), dict_second.t());
                const float *cf = corr_first.data_ptr<float>();
                float *c = corr.data_ptr<float>();
                at::parallel_for(0, nm, 1, [&](int64_t m0, int64_t m1) {  // memory-bound: on every thread
                    for (int64_t m = m0; m < m1; ++m) {
                        const float *src = cf + row_of(m) * P * N;
                        float *row = c + m * P * N;
                        for (int64_t i = 0; i < P * N; ++i) row[i] += src[i];
                    }
                });
            }
            at::Tensor support = support_buf.narrow(0, 0, nm * P);
            at::Tensor value = value_buf.narrow(0, 0, nm * P);
            at::Tensor xsq = xsq_buf.narrow(0, 0, nm * P), rsq = rsq_buf.narrow(0, 0, nm * P);
            at::Tensor pool = pool_buf.narrow(0, 0, nm);
            int got;
            {
                Span time(kPicks);
                got = mp_encode(corr.data_ptr<float>(), gram.data_ptr<float>(), dict.data_ptr<float>(),
                                x.data_ptr<float>(), support.data_ptr<int32_t>(), value.data_ptr<float>(),
                                xsq.data_ptr<float>(), rsq.data_ptr<float>(), pool.data_ptr<float>(), nm * P, P,
                                static_cast<int>(N), static_cast<int>(D), static_cast<int>(k), threads);
            }
            TORCH_CHECK(got > 0, "the native kernel refused N=", N, ", D=", D, ", k=", k);
            const float *xs = xsq.data_ptr<float>(), *rsp = rsq.data_ptr<float>(), *pl = pool.data_ptr<float>();
            for (int64_t m = 0; m < nm; ++m) {  // eq. 2.3 per pair, and its pooled activity into its place
                double e = 0.0;
                for (int64_t p = 0; p < P; ++p) e += rsp[m * P + p] / (xs[m * P + p] + static_cast<float>(kEps));
                err_out[(m0 + m) * n_scales + s] = static_cast<float>(e / static_cast<double>(P));
                float *dst = pool_out + (m0 + m) * pooled.size(1) + (concat ? s * N : 0);
                for (int64_t n = 0; n < N; ++n) dst[n] += pl[m * N + n];
            }
        }
    }
    return {pooled, errors};
}

// A pair of views of each of the B eyes, cropped from the (n, H, W) bank and coded as code_views does: the
// first at (x0, y0) of image index, the second at x0 + shift of image second_index (sub-pixel in x, linearly
// interpolated).  The shift source's binocular pair (envs/vergence.py) takes both from one image (the second
// from the right eye's own copy of it for a blurred or misaligned eye); sideways parallax (envs/parallax.py)
// takes frame t and frame t + 1 of a sweep, shifted by −q.  A phase (B,) moves both views of an eye by the same
// sub-pixel φ (task.subpixel_phase: both views interpolated alike).  With forward = (ax, ay, R), forward motion
// (looming): both windows are centred at (x0 + view/2, y0 + view/2), the second scaled by 1 − shift/R = 1 + q/R
// about the focus of expansion (ax, ay) (image_bank.crop_scaled_views, by the kernel's mp_crop_scaled), and both
// turned outward as envs/parallax.outward turns them (mirrored left-right left of the focus, upside down above).
std::tuple<at::Tensor, at::Tensor> code_pairs(const at::Tensor &images, const at::Tensor &index,
                                              const at::Tensor &second_index, const at::Tensor &x0,
                                              const at::Tensor &y0, const at::Tensor &shift, int64_t view,
                                              at::ArrayRef<double> forward, const at::Tensor &phase,
                                              at::TensorList pyramids,
                                              at::TensorList dicts, at::TensorList grams, at::IntArrayRef windows,
                                              at::IntArrayRef strides, int64_t patch, int64_t k,
                                              at::ArrayRef<double> lrs, bool learn, bool concat) {
    Span op(kOps);
    check_f32(images, "image bank");
    check_f32(shift, "shift");
    TORCH_CHECK(images.dim() == 3, "the image bank must be (n, H, W)");
    for (auto *t : {&index, &second_index, &x0, &y0})
        TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == at::kLong && t->is_contiguous(),
                    "index, second_index, x0 and y0 must be contiguous int64 CPU tensors");
    const int64_t B = index.numel();
    TORCH_CHECK(second_index.numel() == B && x0.numel() == B && y0.numel() == B && shift.numel() == B,
                "one index, second index, x0, y0 and shift per eye");
    TORCH_CHECK(forward.empty() || forward.size() == 3, "forward is () or (focus x, focus y, edge radius)");
    TORCH_CHECK(phase.numel() == 0 || (forward.empty() && phase.numel() == B && phase.scalar_type() == at::kFloat &&
                                       phase.is_contiguous() && phase.device().is_cpu()),
                "phase is empty, or one contiguous float32 CPU sub-pixel phase per eye (sideways pairs only)");
    static thread_local std::vector<int64_t> idx, col, row;
    static thread_local std::vector<float> frac;
    idx.resize(2 * B); col.resize(2 * B); row.resize(2 * B); frac.resize(2 * B);
    const int64_t *ip = index.data_ptr<int64_t>(), *jp = second_index.data_ptr<int64_t>();
    const int64_t *xp = x0.data_ptr<int64_t>(), *yp = y0.data_ptr<int64_t>();
    const float *sp = shift.data_ptr<float>();
    static thread_local Workspace ws;
    at::Tensor views = ws.get(0, {2 * B, view, view}, images.options());
    if (!forward.empty()) {
        static thread_local std::vector<float> cx, cy, scale;
        static thread_local std::vector<uint8_t> flip;
        cx.resize(2 * B); cy.resize(2 * B); scale.resize(2 * B); flip.resize(2 * B);
        const float ax = static_cast<float>(forward[0]), ay = static_cast<float>(forward[1]);
        const float radius = static_cast<float>(forward[2]);
        const int64_t half = view / 2;
        for (int64_t v = 0; v < 2 * B; ++v) {
            const int64_t b = v % B;
            idx[v] = v < B ? ip[b] : jp[b];
            cx[v] = static_cast<float>(xp[b] + half);
            cy[v] = static_cast<float>(yp[b] + half);
            const float q = -sp[b];  // shift = base − state with base 0: exactly −q
            scale[v] = v < B ? 1.0f : 1.0f + q / radius;  // SweepGeometry.scale
            flip[v] = static_cast<uint8_t>((cx[v] - 0.5f < ax ? 1 : 0) | (cy[v] - 0.5f < ay ? 2 : 0));  // outward
        }
        std::optional<Span> crop_time(std::in_place, kCrop);
        const int got = mp_crop_scaled(images.data_ptr<float>(), idx.data(), cx.data(), cy.data(), scale.data(),
                                       flip.data(), ax, ay, views.data_ptr<float>(), 2 * B, images.size(0),
                                       images.size(1), images.size(2), static_cast<int>(view), at::get_num_threads());
        TORCH_CHECK_INDEX(got > 0, "an image index lies outside the ", images.size(0), " × ", images.size(1), " × ",
                          images.size(2), " image bank, or ", view, " px views are larger than the kernel's 1024");
        crop_time.reset();
        return code_views(views, pyramids, dicts, grams, windows, strides, patch, k, lrs, learn, concat);
    }
    // as image_bank.crop: x = float(x0) + shift, split at its floor; with a phase φ (task.subpixel_phase),
    // x = float(x0) + φ and float(x0) + (φ + shift), as envs/vergence.py adds them
    const float *php = phase.numel() ? phase.data_ptr<float>() : nullptr;
    for (int64_t v = 0; v < 2 * B; ++v) {
        const int64_t b = v % B;
        const float x = php ? static_cast<float>(xp[b]) + (v < B ? php[b] : php[b] + sp[b])
                            : static_cast<float>(xp[b]) + (v < B ? 0.0f : sp[b]);
        const float xf = std::floor(x);
        idx[v] = v < B ? ip[b] : jp[b];
        col[v] = static_cast<int64_t>(xf);
        row[v] = yp[b];
        frac[v] = x - xf;
    }
    std::optional<Span> crop_time(std::in_place, kCrop);
    const int got = mp_crop(images.data_ptr<float>(), idx.data(), col.data(), row.data(), frac.data(),
                            views.data_ptr<float>(), 2 * B, images.size(0), images.size(1), images.size(2),
                            static_cast<int>(view), at::get_num_threads());
    TORCH_CHECK_INDEX(got > 0, "a ", view, " px view leaves the ", images.size(0), " × ", images.size(1), " × ",
                      images.size(2), " image bank");
    crop_time.reset();
    return code_views(views, pyramids, dicts, grams, windows, strides, patch, k, lrs, learn, concat);
}



// ---- the agent (features.py, agent.py, nac.py): vectors of a few hundred floats, plain loops ----

// FeatureScaler.scaling / .transform, in the order of features.SCALINGS / TRANSFORMS.
enum Scaling { kStandardizeL2 = 0, kStandardize = 1, kRmsL2 = 2, kL2 = 3, kNone = 4 };

// pooled (B, F) → features (B, F + [bias ≠ 0]) as FeatureScaler.forward.
at::Tensor scale_features(const at::Tensor &pooled, const at::Tensor &mean, const at::Tensor &var, int64_t scaling,
                          bool sqrt_transform, double gain, double bias, double eps) {
    Span op(kOps), time(kAgent);
    check_f32(pooled, "pooled activity");
    check_f32(mean, "feature mean");
    check_f32(var, "feature variance");
    TORCH_CHECK(pooled.dim() == 2 && pooled.size(1) == mean.numel() && var.numel() == mean.numel(),
                "pooled activity must be (B, F) with F the scaler's features");
    TORCH_CHECK(scaling >= 0 && scaling <= kNone, "unknown feature scaling");
    const int64_t B = pooled.size(0), F = pooled.size(1), Fo = F + (bias != 0.0 ? 1 : 0);
    at::Tensor out = at::empty({B, Fo}, pooled.options());
    const float *x = pooled.data_ptr<float>(), *mu = mean.data_ptr<float>(), *va = var.data_ptr<float>();
    float *f = out.data_ptr<float>();
    const float e = static_cast<float>(eps);
    for (int64_t b = 0; b < B; ++b) {
        const float *xb = x + b * F;
        float *fb = f + b * Fo;
        for (int64_t i = 0; i < F; ++i) {
            float v = sqrt_transform ? std::sqrt(std::max(xb[i], 0.0f)) : xb[i];
            if (scaling == kStandardizeL2 || scaling == kStandardize) v = (v - mu[i]) * (1.0f / std::sqrt(va[i] + e));
            else if (scaling == kRmsL2) v = v * (1.0f / std::sqrt(va[i] + mu[i] * mu[i] + e));
            fb[i] = v;
        }
        if (scaling == kStandardizeL2 || scaling == kRmsL2 || scaling == kL2) {
            double ss = 0.0;
            for (int64_t i = 0; i < F; ++i) ss += static_cast<double>(fb[i]) * fb[i];
            const float k = static_cast<float>(gain) / (static_cast<float>(std::sqrt(ss)) + e);
            for (int64_t i = 0; i < F; ++i) fb[i] *= k;
        } else if (scaling == kStandardize) {
            const float k = static_cast<float>(gain / std::sqrt(static_cast<double>(F)));
            for (int64_t i = 0; i < F; ++i) fb[i] *= k;
        }
        if (Fo > F) fb[F] = static_cast<float>(bias);
    }
    return out;
}

// pi (B, A) = softmax(f θᵀ); f (B, F), theta (A, F).
void softmax_policy(const float *f, const float *theta, float *pi, int64_t B, int64_t A, int64_t F) {
    for (int64_t b = 0; b < B; ++b) {
        float *p = pi + b * A;
        float hi = -INFINITY;
        for (int64_t a = 0; a < A; ++a) {
            float z = 0.0f;
            for (int64_t i = 0; i < F; ++i) z += f[b * F + i] * theta[a * F + i];
            p[a] = z;
            hi = std::max(hi, z);
        }
        float sum = 0.0f;
        for (int64_t a = 0; a < A; ++a) sum += p[a] = std::exp(p[a] - hi);
        for (int64_t a = 0; a < A; ++a) p[a] /= sum;
    }
}

// pooled (B, F) → (action (B,) int64 drawn from the Gibbs policy with torch's default generator, as
// torch.distributions.Categorical.sample does; the features (B, F') it was drawn from; π (B, A)).
std::tuple<at::Tensor, at::Tensor, at::Tensor> draw_policy(const at::Tensor &pooled, const at::Tensor &mean,
                                                           const at::Tensor &var, const at::Tensor &theta,
                                                           int64_t scaling, bool sqrt_transform, double gain,
                                                           double bias, double eps) {
    Span time(kAgent);
    at::Tensor f = scale_features(pooled, mean, var, scaling, sqrt_transform, gain, bias, eps);
    check_f32(theta, "theta");
    TORCH_CHECK(theta.dim() == 2 && theta.size(1) == f.size(1), "theta must be (A, F)");
    const int64_t B = f.size(0), A = theta.size(0), F = f.size(1);
    at::Tensor pi = at::empty({B, A}, f.options());
    float *p = pi.data_ptr<float>();
    softmax_policy(f.data_ptr<float>(), theta.data_ptr<float>(), p, B, A, F);
    // torch.multinomial(π, 1)'s own draw (its one-sample path): argmax_a π_a / q_a with q ~ Exp(1) from the
    // default generator, the first of equal maxima; NaN probabilities are refused as multinomial does.
    at::Tensor q = at::empty({B, A}, f.options()).exponential_(1.0);
    const float *qp = q.data_ptr<float>();
    at::Tensor action = at::empty({B}, f.options().dtype(at::kLong));
    int64_t *act = action.data_ptr<int64_t>();
    for (int64_t b = 0; b < B; ++b) {
        int64_t best = 0;
        float hi = -1.0f;
        for (int64_t a = 0; a < A; ++a) {
            const float pa = p[b * A + a];
            TORCH_CHECK(pa >= 0.0f && pa < INFINITY, "probability tensor contains either `inf`, `nan` or element < 0");
            const float z = pa / qp[b * A + a];
            if (z > hi) { hi = z; best = a; }
        }
        act[b] = best;
    }
    return {action, f, pi};
}

// The operator: draw_policy without π.
std::tuple<at::Tensor, at::Tensor> policy_sample(const at::Tensor &pooled, const at::Tensor &mean, const at::Tensor &var,
                                                 const at::Tensor &theta, int64_t scaling, bool sqrt_transform,
                                                 double gain, double bias, double eps) {
    Span op(kOps);
    auto [action, f, pi] = draw_policy(pooled, mean, var, theta, scaling, sqrt_transform, gain, bias, eps);
    return {action, f};
}

at::Tensor nac_core(const at::Tensor &f_t, const at::Tensor &action, const at::Tensor &f_next, const at::Tensor &reward,
                    const at::Tensor &theta, const at::Tensor &w, const at::Tensor &v, const at::Tensor &javg,
                    double alpha, double beta, double xi, double weight_decay, const float *policy = nullptr);

// The recurrences of table 2.1 for a batch of B transitions (the next pooled activity scaled here as
// scale_features does), averaged over the batch, in place on theta
// (A, F), w (A, F), v (F,) and javg (0-d), as NaturalActorCriticLoss.update.  Returns (td_error,
// avg_reward, entropy, natural_gradient_norm).
at::Tensor nac_update(const at::Tensor &f_t, const at::Tensor &action, const at::Tensor &next_pooled,
                      const at::Tensor &reward, const at::Tensor &mean, const at::Tensor &var, int64_t scaling,
                      bool sqrt_transform, double gain, double bias, double eps, const at::Tensor &theta,
                      const at::Tensor &w, const at::Tensor &v, const at::Tensor &javg, double alpha, double beta,
                      double xi, double weight_decay) {
    Span op(kOps), time(kAgent);
    const at::Tensor f_next = scale_features(next_pooled, mean, var, scaling, sqrt_transform, gain, bias, eps);
    return nac_core(f_t, action, f_next, reward, theta, w, v, javg, alpha, beta, xi, weight_decay);
}

at::Tensor nac_core(const at::Tensor &f_t, const at::Tensor &action, const at::Tensor &f_next, const at::Tensor &reward,
                    const at::Tensor &theta, const at::Tensor &w, const at::Tensor &v, const at::Tensor &javg,
                    double alpha, double beta, double xi, double weight_decay, const float *policy) {
    Span time(kAgent);
    for (auto *t : {&f_t, &reward, &theta, &w, &v, &javg}) check_f32(*t, "NAC tensors");
    TORCH_CHECK(action.device().is_cpu() && action.scalar_type() == at::kLong && action.is_contiguous(),
                "action must be contiguous int64");
    const int64_t B = f_t.size(0), F = f_t.size(1), A = theta.size(0);
    TORCH_CHECK(f_next.sizes() == f_t.sizes() && reward.numel() == B && action.numel() == B && theta.size(1) == F &&
                    w.sizes() == theta.sizes() && v.numel() == F && javg.numel() == 1,
                "NAC tensors do not fit together");
    const float *f = f_t.data_ptr<float>(), *fn = f_next.data_ptr<float>(), *r = reward.data_ptr<float>();
    const int64_t *act = action.data_ptr<int64_t>();
    float *th = theta.data_ptr<float>(), *wp = w.data_ptr<float>(), *vp = v.data_ptr<float>(), *j = javg.data_ptr<float>();
    float rmean = 0.0f;
    for (int64_t b = 0; b < B; ++b) rmean += r[b];
    rmean /= static_cast<float>(B);
    *j = *j * static_cast<float>(1.0 - xi) + static_cast<float>(xi) * rmean;  // Ĵ_{t+1}
    std::vector<float> pi(B * A), delta(B), coef(B * A);
    if (policy)  // π(·|s_t) as the draw computed it (θ has not changed since)
        std::copy(policy, policy + B * A, pi.begin());
    else
        softmax_policy(f, th, pi.data(), B, A, F);
    double td = 0.0, entropy = 0.0;
    for (int64_t b = 0; b < B; ++b) {
        float vf = 0.0f, vfn = 0.0f;
        for (int64_t i = 0; i < F; ++i) {
            vf += vp[i] * f[b * F + i];
            vfn += vp[i] * fn[b * F + i];
        }
        delta[b] = r[b] - *j + (vfn - vf);
        td += delta[b];
        float wpsi = 0.0f;  // ψ·w = Σ_a (e_a − π)_a (w_a·f)
        for (int64_t a = 0; a < A; ++a) {
            const float e = (a == act[b] ? 1.0f : 0.0f) - pi[b * A + a];
            float wf = 0.0f;
            for (int64_t i = 0; i < F; ++i) wf += wp[a * F + i] * f[b * F + i];
            wpsi += e * wf;
            coef[b * A + a] = e;
            const float p = pi[b * A + a];
            entropy -= p * std::log(std::max(p, 1e-12f));
        }
        for (int64_t a = 0; a < A; ++a) coef[b * A + a] *= delta[b] - wpsi;
    }
    const float ab = static_cast<float>(alpha / static_cast<double>(B));
    for (int64_t a = 0; a < A; ++a)  // w_{t+1} = w + α/B Σ_b (e_b (δ_b − ψ_b·w)) ⊗ f_b
        for (int64_t b = 0; b < B; ++b) {
            const float c = ab * coef[b * A + a];
            for (int64_t i = 0; i < F; ++i) wp[a * F + i] += c * f[b * F + i];
        }
    for (int64_t b = 0; b < B; ++b) {  // v_{t+1} = v + α/B Σ_b δ_b f_b
        const float c = ab * delta[b];
        for (int64_t i = 0; i < F; ++i) vp[i] += c * f[b * F + i];
    }
    const float decay = static_cast<float>(1.0 - beta * weight_decay), bt = static_cast<float>(beta);
    double wsq = 0.0;
    for (int64_t i = 0; i < A * F; ++i) {
        th[i] = th[i] * decay + bt * wp[i];
        wsq += static_cast<double>(wp[i]) * wp[i];
    }
    for (auto *t : {&theta, &w, &v, &javg}) t->unsafeGetTensorImpl()->bump_version();
    at::Tensor diag = at::empty({4}, f_t.options());
    float *d = diag.data_ptr<float>();
    d[0] = static_cast<float>(td / static_cast<double>(B));
    d[1] = *j;
    d[2] = static_cast<float>(entropy / static_cast<double>(B));
    d[3] = static_cast<float>(std::sqrt(wsq));
    return diag;
}

// FeatureScaler.update: fold pooled (B, F) into the running mean and variance (count += 1, rate ρ =
// max(1/count, rate)); returns nothing, in place.
void stats_update(const at::Tensor &pooled, const at::Tensor &mean, const at::Tensor &var, const at::Tensor &count,
                  bool sqrt_transform, double rate) {
    Span op(kOps), time(kAgent);
    check_f32(pooled, "pooled activity");
    check_f32(mean, "feature mean");
    check_f32(var, "feature variance");
    TORCH_CHECK(count.device().is_cpu() && count.scalar_type() == at::kLong && count.numel() == 1, "count must be int64");
    const int64_t B = pooled.size(0), F = mean.numel();
    TORCH_CHECK(pooled.dim() == 2 && pooled.size(1) == F && var.numel() == F, "pooled activity must be (B, F)");
    int64_t *n = count.data_ptr<int64_t>();
    *n += 1;
    const float rho = static_cast<float>(std::max(1.0 / static_cast<double>(*n), rate));
    const float *x = pooled.data_ptr<float>();
    float *mu = mean.data_ptr<float>(), *va = var.data_ptr<float>();
    auto pre = [&](int64_t b, int64_t i) { return sqrt_transform ? std::sqrt(std::max(x[b * F + i], 0.0f)) : x[b * F + i]; };
    for (int64_t i = 0; i < F; ++i) {
        float m = 0.0f;
        for (int64_t b = 0; b < B; ++b) m += pre(b, i);
        mu[i] += rho * (m / static_cast<float>(B) - mu[i]);
        if (B == 1) {  // one sample: no spread to measure on the first update
            if (*n > 1) {
                const float d = pre(0, i) - mu[i];
                va[i] = va[i] * (1.0f - rho) + rho * d * d;
            }
        } else {
            float s = 0.0f;
            for (int64_t b = 0; b < B; ++b) {
                const float d = pre(b, i) - mu[i];
                s += d * d;
            }
            va[i] = va[i] * (1.0f - rho) + rho * (s / static_cast<float>(B));
        }
    }
    for (auto *t : {&mean, &var, &count}) t->unsafeGetTensorImpl()->bump_version();
}


// One whole training step of a task whose views are a pair (fused.py): vergence on the shift source
// (envs/vergence.py: both views of one image, the eye state the vergence, base the input disparity), sideways
// motion parallax (envs/parallax.py: frame t and frame t + 1 of a sweep, the eye state q, base 0) and, with
// forward = (focus x, focus y, R), looming (the same sweep's frames, frame t + 1's window scaled by 1 + q/R).
// Draw each eye's action from the Gibbs policy at its pooled activity, turn the eyes (state += actions[a],
// clipped to [min_state, max_state]; iteration += 1, both in place), crop, code and learn from the new views
// (code_pairs at shift = base − state), reward −Σ_scales e (eq. 2.15), the truncation flag (iteration ≥
// period) and the natural actor-critic's update.  Returns (action (B,), next pooled activity (B, F),
// reconstruction errors (B, scales), reward (B, 1), base, state, shift and iteration after the move (B, 1)
// each, done, terminated and truncated (B, 1) bool, the NAC diagnostics td_error, avg_reward, entropy,
// natural_gradient_norm (0-d)).  With update_stats, and no stimulus ended, the feature statistics also take
// the next pooled activity (FeatureScaler.update).
std::vector<at::Tensor> pair_step(
    const at::Tensor &pooled, const at::Tensor &mean, const at::Tensor &var, int64_t scaling, bool sqrt_transform,
    double gain, double bias, double eps, const at::Tensor &theta, const at::Tensor &w, const at::Tensor &v,
    const at::Tensor &javg, double alpha, double beta, double xi, double weight_decay, const at::Tensor &images,
    const at::Tensor &index, const at::Tensor &second_index, const at::Tensor &x0, const at::Tensor &y0,
    const at::Tensor &disparity, const at::Tensor &vergence, const at::Tensor &iteration, const at::Tensor &actions,
    double min_state, double max_state, int64_t period, int64_t view, at::ArrayRef<double> forward,
    const at::Tensor &phase, at::TensorList pyramids, at::TensorList dicts, at::TensorList grams,
    at::IntArrayRef windows, at::IntArrayRef strides, int64_t patch, int64_t k, at::ArrayRef<double> lrs, bool learn,
    bool concat, const at::Tensor &count, double stats_rate, bool update_stats) {
    Span op(kOps);
    std::optional<Span> agent_time(std::in_place, kAgent);
    auto [action, f, pi] = draw_policy(pooled, mean, var, theta, scaling, sqrt_transform, gain, bias, eps);
    check_f32(disparity, "base");
    check_f32(vergence, "eye state");
    check_f32(actions, "actions");
    TORCH_CHECK(iteration.scalar_type() == at::kLong && iteration.is_contiguous(), "iteration must be contiguous int64");
    const int64_t B = action.size(0), A = actions.numel();
    TORCH_CHECK(disparity.numel() == B && vergence.numel() == B && iteration.numel() == B, "one state per eye");
    const int64_t *act = action.data_ptr<int64_t>();
    float *verg = vergence.data_ptr<float>();
    int64_t *it = iteration.data_ptr<int64_t>();
    const float *acts = actions.data_ptr<float>(), *disp = disparity.data_ptr<float>();
    const float lo = static_cast<float>(min_state), hi = static_cast<float>(max_state);
    at::Tensor retinal = at::empty({B, 1}, pooled.options());
    float *ret = retinal.data_ptr<float>();
    for (int64_t b = 0; b < B; ++b) {
        TORCH_CHECK(act[b] >= 0 && act[b] < A, "action index out of range");
        verg[b] = std::min(std::max(verg[b] + acts[act[b]], lo), hi);
        it[b] += 1;
        ret[b] = disp[b] - verg[b];
    }
    vergence.unsafeGetTensorImpl()->bump_version();
    iteration.unsafeGetTensorImpl()->bump_version();
    agent_time.reset();
    auto [next_pooled, errors] = code_pairs(images, index, second_index, x0, y0, retinal, view, forward, phase, pyramids,
                                            dicts, grams, windows, strides, patch, k, lrs, learn, concat);
    const int64_t n_scales = errors.size(1);
    agent_time.emplace(kAgent);
    at::Tensor reward = at::empty({B, 1}, pooled.options());
    at::Tensor done = at::empty({B, 1}, pooled.options().dtype(at::kBool));
    const float *e = errors.data_ptr<float>();
    float *r = reward.data_ptr<float>();
    bool *dn = done.data_ptr<bool>();
    for (int64_t b = 0; b < B; ++b) {
        float sum = 0.0f;
        for (int64_t s = 0; s < n_scales; ++s) sum += e[b * n_scales + s];
        r[b] = -sum;  // eq. 2.15
        dn[b] = it[b] >= period;
    }
    const at::Tensor f_next = scale_features(next_pooled, mean, var, scaling, sqrt_transform, gain, bias, eps);
    at::Tensor diag = nac_core(f, action, f_next, reward, theta, w, v, javg, alpha, beta, xi, weight_decay,
                               pi.data_ptr<float>());
    bool any_done = false;
    for (int64_t b = 0; b < B; ++b) any_done |= dn[b];
    // The next state is the next view where no stimulus ended: its statistics now (the caller folds in
    // the new stimuli's first views itself where one did).
    if (update_stats && !any_done) stats_update(next_pooled, mean, var, count, sqrt_transform, stats_rate);
    const float *dg = diag.data_ptr<float>();
    auto scalar = [&](int i) { return at::scalar_tensor(dg[i], pooled.options()); };
    return {action, next_pooled, errors, reward, disparity.view({B, 1}).clone(), vergence.view({B, 1}).clone(),
            retinal, iteration.view({B, 1}).clone(), done, at::zeros_like(done), done.clone(),
            scalar(0), scalar(1), scalar(2), scalar(3)};
}

// The C kernel's jobs on torch's intra-op pool (mp_set_runner): one task a job, as many at once as the pool has
// threads.  Inside a parallel region (a nested call) they run one after the other on the calling thread.
void pool_runner(void *(*fn)(void *), void *jobs, size_t size, int threads) {
    auto job = [&](int64_t t) { fn(static_cast<char *>(jobs) + static_cast<size_t>(t) * size); };
    if (at::in_parallel_region() || at::get_num_threads() < 2) {
        for (int64_t t = 0; t < threads; ++t) job(t);
        return;
    }
    at::parallel_for(0, threads, 1, [&](int64_t t0, int64_t t1) {
        for (int64_t t = t0; t < t1; ++t) job(t);
    });
}

#ifdef _OPENMP  // built with -fopenmp (operators.py): ATen's parallel_for runs on torch's pool, not serially
const bool kPoolRunner = (mp_set_runner(pool_runner), true);
#endif

}  // namespace

TORCH_LIBRARY(motionparallax, m) {
    m.def("code_views(Tensor views, Tensor[] pyramids, Tensor(a!)[] dicts, Tensor(b!)[] grams, int[] windows, int[] strides, "
          "int patch, int k, float[] lrs, bool learn, bool concat) -> (Tensor, Tensor)");
    m.impl("code_views", c10::DispatchKey::CPU, TORCH_FN(code_views));
    m.def("code_shared(Tensor first, Tensor second, Tensor which, Tensor[] pyramids, Tensor[] dicts, Tensor[] grams, "
          "int[] windows, int[] strides, int patch, int k, float[] lrs, bool learn, bool concat, Tensor[] prepared) "
          "-> (Tensor, Tensor)",
          TORCH_FN(code_shared));
    m.def("prepare_shared(Tensor first, Tensor[] pyramids, Tensor[] dicts, int[] windows, int[] strides, int patch) "
          "-> Tensor[]",
          TORCH_FN(prepare_shared));
    m.def("code_pairs(Tensor images, Tensor index, Tensor second_index, Tensor x0, Tensor y0, Tensor shift, int view, "
          "float[] forward, Tensor phase, Tensor[] pyramids, Tensor(a!)[] dicts, Tensor(b!)[] grams, int[] windows, int[] strides, int patch, int k, "
          "float[] lrs, bool learn, bool concat) -> (Tensor, Tensor)", TORCH_FN(code_pairs));
    m.def("pair_step(Tensor pooled, Tensor(j!) mean, Tensor(k!) var, int scaling, bool sqrt_transform, float gain, "
          "float bias, float eps, Tensor(a!) theta, Tensor(b!) w, Tensor(c!) v, Tensor(d!) avg_reward, float alpha, "
          "float beta, float xi, float weight_decay, Tensor images, Tensor index, Tensor second_index, Tensor x0, "
          "Tensor y0, Tensor base, Tensor(e!) state, Tensor(f!) iteration, Tensor actions, float min_state, "
          "float max_state, int period, int view, float[] forward, Tensor phase, Tensor[] pyramids, Tensor(g!)[] dicts, Tensor(h!)[] grams, int[] windows, "
          "int[] strides, int patch, int k, float[] lrs, bool learn, bool concat, Tensor(i!) count, float stats_rate, "
          "bool update_stats) -> Tensor[]", TORCH_FN(pair_step));
    m.def("scale_features(Tensor pooled, Tensor mean, Tensor var, int scaling, bool sqrt_transform, float gain, "
          "float bias, float eps) -> Tensor", TORCH_FN(scale_features));
    m.def("policy_sample(Tensor pooled, Tensor mean, Tensor var, Tensor theta, int scaling, bool sqrt_transform, "
          "float gain, float bias, float eps) -> (Tensor, Tensor)", TORCH_FN(policy_sample));
    m.def("nac_update(Tensor features, Tensor action, Tensor next_pooled, Tensor reward, Tensor mean, Tensor var, "
          "int scaling, bool sqrt_transform, float gain, float bias, float eps, Tensor(a!) theta, Tensor(b!) w, "
          "Tensor(c!) v, Tensor(d!) avg_reward, float alpha, float beta, float xi, float weight_decay) -> Tensor",
          TORCH_FN(nac_update));
    m.def("stats_update(Tensor pooled, Tensor(a!) mean, Tensor(b!) var, Tensor(c!) count, bool sqrt_transform, "
          "float rate) -> ()", TORCH_FN(stats_update));
    m.def("profile(bool on) -> Tensor", TORCH_FN(profile));
}
