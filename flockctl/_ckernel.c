/* flockctl._ckernel: the numba kernel of flockctl/fast.py compiled ahead of time (C, at install).
 *
 * Optional: setup.py builds it when a C compiler is present (``flockctl sim --kernel c``); the
 * Python side is flockctl/ckernel.py, which allocates the arrays. numpy stays the default and the
 * reference. The three functions below are fast.py's ``_neighbours``, ``_step`` and ``_run``, line
 * for line: per model step the same quantities as flockctl.model.flocking.accel_batch (the paper's
 * eq. 2 per pair, the same guards, the same clip and tanh speed constraint of ``integrate``), the
 * pairs summed in the same order as the numba kernel; tests/model/test_ckernel.py pins it to the
 * numpy ``Flock``. Only the growth of the work arrays differs: here ``run`` grows them itself
 * (malloc) and redoes the step, where fast.py returns to Python to do it.
 *
 * ``metrics_series`` is every sample's metrics of a run (flockctl.model.metrics.flock_metrics_series,
 * its every-pair form), used by ``--kernel c`` after the run, pinned to the numpy form by
 * tests/model/test_ckernel.py.
 *
 * ``field_steps`` (the end of the file) is another thing: the model-step loop of the onboard field
 * law's fused tick (flockctl/agent/law.py, FieldLaw._step_fused), pinned to the Python loop and to
 * FieldLaw.step_reference by tests/agent/test_law_fused.py.
 *
 * Plain CPython C API and the buffer protocol (no numpy headers). Every buffer is checked
 * (float64, C-contiguous, shape, writable where written) before the loop; the loop runs without
 * the GIL and never indexes outside the arrays, whatever the numbers in them (a NaN position
 * takes part in no pair; an absurd extent falls back to all pairs).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#define COINCIDENT_M 1e-9 /* as flockctl.model.flocking */
#define MAXDIM 3

typedef Py_ssize_t idx;

typedef struct { /* the work arrays of fast.run_flock */
    idx width;   /* row width of nbr */
    idx *nbr;    /* (N, width): agent i's neighbours j > i */
    idx *nnb;    /* (N,) */
    double *cnt; /* (N,) |N_i| */
    double *wgt; /* (N,) w_i */
    double *acc; /* (N, m) */
    idx *cq;     /* (N, m) cell coordinates */
    idx *key;    /* (N,) cell index */
    idx *order;  /* (N,) agents sorted by cell */
    idx nstart;  /* length of start */
    idx *start;  /* (nstart,) cell bounds */
    idx offs[27 * MAXDIM]; /* the 3^m neighbouring cell offsets */
    idx noffs;
} Work;

enum { NB_OK = 0, NB_ROW_FULL = 1, NB_CELLS_FULL = 2 };

/* Every pair i < j within r of agents lo..hi-1, as nbr[i, :nnb[i]] (j > i), and each agent's
 * |N_i| into cnt (the same test as accel_batch's mask: the same pairs). Returns NB_ROW_FULL if a
 * row is full, NB_CELLS_FULL if the cell table is too small (the caller grows it and retries).
 * Cell list (side r, counting sort), or every pair of the group when ``dense``. */
#if defined(__GNUC__)
#define ALWAYS_INLINE inline __attribute__((always_inline))
#else
#define ALWAYS_INLINE inline
#endif

static ALWAYS_INLINE int neighbours_m(const double *p, const idx m, idx lo, idx hi, double r,
                                      int dense, Work *w)
{
    const double r2 = r * r;
    const idx width = w->width;
    idx *nbr = w->nbr, *nnb = w->nnb;
    double *cnt = w->cnt;
    for (idx i = lo; i < hi; i++) {
        nnb[i] = 0;
        cnt[i] = 0.0;
    }
    if (dense) {
        for (idx i = lo; i < hi; i++) {
            for (idx j = i + 1; j < hi; j++) {
                double d2 = 0.0;
                for (idx c = 0; c < m; c++) {
                    double dc = p[j * m + c] - p[i * m + c];
                    d2 += dc * dc;
                }
                if (d2 <= r2) {
                    if (nnb[i] >= width)
                        return NB_ROW_FULL;
                    nbr[i * width + nnb[i]] = j;
                    nnb[i] += 1;
                    cnt[i] += 1.0;
                    cnt[j] += 1.0;
                }
            }
        }
        return NB_OK;
    }
    idx ext[MAXDIM];
    double origin[MAXDIM];
    double ncell_d = 1.0;
    for (idx c = 0; c < m; c++) {
        double mn = p[lo * m + c], mx = p[lo * m + c];
        for (idx i = lo; i < hi; i++) {
            if (p[i * m + c] < mn)
                mn = p[i * m + c];
            if (p[i * m + c] > mx)
                mx = p[i * m + c];
        }
        origin[c] = mn;
        double e = floor((mx - mn) / r) + 1.0;
        if (!(e >= 1.0 && e <= (double)w->nstart)) /* also NaN: no integer conversion of it */
            return NB_CELLS_FULL;
        ext[c] = (idx)e;
        ncell_d *= e;
    }
    if (!(ncell_d + 1.0 <= (double)w->nstart))
        return NB_CELLS_FULL; /* caller grows the work arrays */
    const idx ncell = (idx)ncell_d;
    idx *cq = w->cq, *key = w->key, *start = w->start, *order = w->order;
    for (idx i = lo; i < hi; i++) {
        idx kk = 0;
        for (idx c = 0; c < m; c++) {
            double qd = floor((p[i * m + c] - origin[c]) / r);
            idx q = 0;
            if (qd >= (double)ext[c]) /* NaN compares false: cell 0, its pairs fail d2 <= r2 */
                q = ext[c] - 1;
            else if (qd > 0.0)
                q = (idx)qd;
            cq[i * m + c] = q;
            kk = kk * ext[c] + q;
        }
        key[i] = kk;
    }
    for (idx j = 0; j < ncell + 1; j++)
        start[j] = 0;
    for (idx i = lo; i < hi; i++)
        start[key[i] + 1] += 1;
    for (idx j = 0; j < ncell; j++)
        start[j + 1] += start[j];
    for (idx i = lo; i < hi; i++) { /* counting sort; start[key] is then the end of each cell */
        order[lo + start[key[i]]] = i;
        start[key[i]] += 1;
    }
    for (idx i = lo; i < hi; i++) {
        for (idx o = 0; o < w->noffs; o++) {
            int ok = 1;
            idx nk = 0;
            for (idx c = 0; c < m; c++) {
                idx qc = cq[i * m + c] + w->offs[o * m + c];
                if (qc < 0 || qc >= ext[c]) {
                    ok = 0;
                    break;
                }
                nk = nk * ext[c] + qc;
            }
            if (!ok)
                continue;
            idx b0 = nk > 0 ? start[nk - 1] : 0;
            for (idx b = b0; b < start[nk]; b++) {
                idx j = order[lo + b];
                if (j <= i)
                    continue;
                double d2 = 0.0;
                for (idx c = 0; c < m; c++) {
                    double dc = p[j * m + c] - p[i * m + c];
                    d2 += dc * dc;
                }
                if (d2 <= r2) {
                    if (nnb[i] >= width)
                        return NB_ROW_FULL;
                    nbr[i * width + nnb[i]] = j;
                    nnb[i] += 1;
                    cnt[i] += 1.0;
                    cnt[j] += 1.0;
                }
            }
        }
    }
    return NB_OK;
}

/* One model step of every agent from the pairs in nbr (accel_batch's terms, pair by pair:
 * agent i gets +(w_i e + d - c_i u), agent j -(w_j e + d - c_j u)). */
static ALWAYS_INLINE void step_m(double *p, double *v, const double *p0, idx N, const idx m,
                                  double t, double vmax, double s_lim, double k_thr, double dt,
                                  int model, Work *w)
{
    const double tt = t > dt ? t : dt;
    const idx width = w->width;
    const idx *nbr = w->nbr, *nnb = w->nnb;
    const double *cnt = w->cnt;
    double *wgt = w->wgt, *acc = w->acc;
    for (idx i = 0; i < N; i++) {
        double c_i = cnt[i], wi;
        if (model == 0) {
            wi = c_i / tt;
            if (k_thr * c_i > wi)
                wi = k_thr * c_i;
        } else if (model == 1) {
            wi = c_i / tt;
        } else {
            wi = c_i > 0 ? 1.0 / c_i : 0.0;
        }
        wgt[i] = wi;
        for (idx c = 0; c < m; c++)
            acc[i * m + c] = 0.0;
    }
    for (idx i = 0; i < N; i++) {
        double c_i = cnt[i], w_i = wgt[i];
        for (idx a = 0; a < nnb[i]; a++) {
            idx j = nbr[i * width + a];
            double c_j = cnt[j], w_j = wgt[j];
            double d2 = 0.0;
            for (idx c = 0; c < m; c++) {
                double dc = p[j * m + c] - p[i * m + c];
                d2 += dc * dc;
            }
            double dd = d2 > COINCIDENT_M * COINCIDENT_M ? d2 : COINCIDENT_M * COINCIDENT_M;
            double inv = 1.0 / sqrt(dd);
            for (idx c = 0; c < m; c++) {
                double dc = p[j * m + c] - p[i * m + c];
                double uc = dc * inv;
                double ec;
                if (model == 2)
                    ec = v[j * m + c] - v[i * m + c];
                else
                    ec = dc - (p0[j * m + c] - p0[i * m + c]);
                acc[i * m + c] += w_i * ec + dc - c_i * uc;
                acc[j * m + c] -= w_j * ec + dc - c_j * uc;
            }
        }
    }
    for (idx i = 0; i < N; i++) {
        /* clip_norm(acc, s) */
        double nrm = 0.0;
        for (idx c = 0; c < m; c++)
            nrm += acc[i * m + c] * acc[i * m + c];
        nrm = sqrt(nrm);
        double scale = s_lim / (nrm > 1e-300 ? nrm : 1e-300);
        if (scale > 1.0)
            scale = 1.0;
        /* integrate: v <- v_max tanh(|v + a dt| / v_max) (v + a dt) / |v + a dt| */
        double sp = 0.0;
        for (idx c = 0; c < m; c++) {
            v[i * m + c] = v[i * m + c] + acc[i * m + c] * scale * dt;
            sp += v[i * m + c] * v[i * m + c];
        }
        sp = sqrt(sp);
        if (sp < 1e-12)
            sp = 1e-12;
        double f = vmax * tanh(sp / vmax) / sp;
        for (idx c = 0; c < m; c++)
            v[i * m + c] = v[i * m + c] * f;
    }
    for (idx i = 0; i < N; i++)
        for (idx c = 0; c < m; c++)
            p[i * m + c] = p[i * m + c] + v[i * m + c] * dt;
}

/* The two functions above with the dimension a constant (2 or 3): the compiler unrolls the
 * loops over the components. The same operations in the same order on every number. */
static int neighbours(const double *p, idx m, idx lo, idx hi, double r, int dense, Work *w)
{
    return m == 2 ? neighbours_m(p, 2, lo, hi, r, dense, w) : neighbours_m(p, 3, lo, hi, r, dense, w);
}

static void step(double *p, double *v, const double *p0, idx N, idx m, double t, double vmax,
                 double s_lim, double k_thr, double dt, int model, Work *w)
{
    if (m == 2)
        step_m(p, v, p0, N, 2, t, vmax, s_lim, k_thr, dt, model, w);
    else
        step_m(p, v, p0, N, 3, t, vmax, s_lim, k_thr, dt, model, w);
}

static void work_free(Work *w)
{
    free(w->nbr);
    free(w->nnb);
    free(w->cnt);
    free(w->wgt);
    free(w->acc);
    free(w->cq);
    free(w->key);
    free(w->order);
    free(w->start);
    memset(w, 0, sizeof(*w));
}

/* calloc of n elements of size sz, NULL (never a wrapped size) if n * sz would overflow */
static void *alloc(idx n, size_t sz)
{
    if (n < 1)
        n = 1;
    if ((size_t)n > ((size_t)-1) / sz)
        return NULL;
    return calloc((size_t)n, sz);
}

static int work_init(Work *w, idx N, idx m)
{
    memset(w, 0, sizeof(*w));
    w->width = 32;
    w->nstart = 4 * N + 64;
    w->nbr = alloc(N * w->width, sizeof(idx));
    w->nnb = alloc(N, sizeof(idx));
    w->cnt = alloc(N, sizeof(double));
    w->wgt = alloc(N, sizeof(double));
    w->acc = alloc(N * m, sizeof(double));
    w->cq = alloc(N * m, sizeof(idx));
    w->key = alloc(N, sizeof(idx));
    w->order = alloc(N, sizeof(idx));
    w->start = alloc(w->nstart, sizeof(idx));
    w->noffs = 0;
    idx total = m == 2 ? 9 : 27;
    for (idx o = 0; o < total; o++) { /* itertools.product((-1, 0, 1), repeat=m) */
        idx rest = o;
        for (idx c = m - 1; c >= 0; c--) {
            w->offs[o * m + c] = rest % 3 - 1;
            rest /= 3;
        }
    }
    w->noffs = total;
    if (!(w->nbr && w->nnb && w->cnt && w->wgt && w->acc && w->cq && w->key && w->order && w->start)) {
        work_free(w);
        return -1;
    }
    return 0;
}

/* Steps step0 .. step0 + steps - 1, sampling into out_p / out_v[s] after every ``every``-th;
 * returns the next sample index, or -1 if memory ran out. */
static idx run_steps(double *p, double *v, const double *p0, idx N, idx m, long long step0,
                     long long steps, long long every, idx n_group, double r, double vmax,
                     double s_lim, double k_thr, double dt, int model, int dense, double *out_p,
                     double *out_v, idx s, Work *w)
{
    for (long long k = step0; k < step0 + steps; k++) {
        for (idx lo = 0; lo < N; lo += n_group) {
            int st = neighbours(p, m, lo, lo + n_group, r, dense, w);
            if (st == NB_ROW_FULL) { /* a row was full: widen the rows, redo this step */
                idx width = 2 * w->width;
                free(w->nbr);
                w->nbr = alloc(N * width, sizeof(idx));
                if (w->nbr == NULL)
                    return -1;
                w->width = width;
                lo = -n_group; /* the earlier groups' rows are gone too: from the first group */
                continue;
            }
            if (st == NB_CELLS_FULL) { /* the cell table: grow it, or an absurdly sparse cloud */
                idx nstart = 2 * w->nstart;
                if (nstart > 64 * N + ((idx)1 << 24)) {
                    dense = 1; /* all pairs */
                } else {
                    free(w->start);
                    w->start = alloc(nstart, sizeof(idx));
                    if (w->start == NULL)
                        return -1;
                    w->nstart = nstart;
                }
                lo = -n_group;
                continue;
            }
        }
        step(p, v, p0, N, m, (double)k * dt, vmax, s_lim, k_thr, dt, model, w);
        if ((k + 1) % every == 0) {
            memcpy(out_p + s * N * m, p, sizeof(double) * N * m);
            memcpy(out_v + s * N * m, v, sizeof(double) * N * m);
            s += 1;
        }
    }
    return s;
}

/* Get a C-contiguous buffer of ``ndim`` dimensions whose items are ``fmt`` ("d": float64, "?":
 * bool) of ``itemsize`` bytes; writable if asked. 0 or -1. */
static int get_typed_buffer(PyObject *obj, Py_buffer *view, const char *name, int ndim,
                            int writable, const char *fmt, Py_ssize_t itemsize, const char *what)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_ValueError, "%s must be a %sC-contiguous %s array", name,
                     writable ? "writable " : "", what);
        return -1;
    }
    const char *f = view->format ? view->format : "B";
    if (f[0] == '=' || f[0] == '<' || f[0] == '@')
        f++;
    if (view->itemsize != itemsize || strcmp(f, fmt) != 0) {
        PyErr_Format(PyExc_ValueError, "%s must be %s, got format %s", name, what,
                     view->format ? view->format : "B");
        PyBuffer_Release(view);
        return -1;
    }
    if (view->ndim != ndim) {
        PyErr_Format(PyExc_ValueError, "%s must have %d dimensions, got %d", name, ndim, view->ndim);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* Get a float64, C-contiguous buffer of ``ndim`` dimensions; writable if asked. 0 or -1. */
static int get_buffer(PyObject *obj, Py_buffer *view, const char *name, int ndim, int writable)
{
    return get_typed_buffer(obj, view, name, ndim, writable, "d", 8, "float64");
}

PyDoc_STRVAR(run_doc,
"run(p, v, p0, out_p, out_v, step0, steps, every, s0, n_group, r, vmax, s_lim, k_thr, dt, model, dense)\n"
"--\n\n"
"Integrate model steps step0 .. step0 + steps - 1 in place on p, v (N, m) float64 (m = 2 or 3),\n"
"p0 (N, m) the reference positions; after every ``every``-th step the state is copied into\n"
"out_p[s], out_v[s] (S, N, m), from s = s0. Groups of n_group contiguous agents never interact.\n"
"model: 0 position, 1 nothreshold, 2 posvel. Returns the next sample index.\n"
"Use flockctl.ckernel.run_flock, which allocates the arrays.");

static PyObject *ck_run(PyObject *self, PyObject *args)
{
    PyObject *op, *ov, *op0, *oout_p, *oout_v;
    long long step0, steps, every;
    Py_ssize_t s0, n_group;
    double r, vmax, s_lim, k_thr, dt;
    int model, dense;
    if (!PyArg_ParseTuple(args, "OOOOOLLLnndddddip:run", &op, &ov, &op0, &oout_p, &oout_v, &step0,
                          &steps, &every, &s0, &n_group, &r, &vmax, &s_lim, &k_thr, &dt, &model,
                          &dense))
        return NULL;
    Py_buffer bp = {0}, bv = {0}, bp0 = {0}, bop = {0}, bov = {0};
    PyObject *result = NULL;
    if (get_buffer(op, &bp, "p", 2, 1) < 0)
        goto done;
    if (get_buffer(ov, &bv, "v", 2, 1) < 0)
        goto done;
    if (get_buffer(op0, &bp0, "p0", 2, 0) < 0)
        goto done;
    if (get_buffer(oout_p, &bop, "out_p", 3, 1) < 0)
        goto done;
    if (get_buffer(oout_v, &bov, "out_v", 3, 1) < 0)
        goto done;
    const idx N = bp.shape[0], m = bp.shape[1];
    if (m != 2 && m != 3) {
        PyErr_Format(PyExc_ValueError, "p must be (N, 2) or (N, 3), got (%zd, %zd)", N, m);
        goto done;
    }
    if (bv.shape[0] != N || bv.shape[1] != m || bp0.shape[0] != N || bp0.shape[1] != m) {
        PyErr_SetString(PyExc_ValueError, "p, v and p0 must have the same shape (N, m)");
        goto done;
    }
    if (bop.shape[1] != N || bop.shape[2] != m || bov.shape[0] != bop.shape[0] ||
        bov.shape[1] != N || bov.shape[2] != m) {
        PyErr_SetString(PyExc_ValueError, "out_p and out_v must both be (S, N, m)");
        goto done;
    }
    if (N < 1 || n_group < 1 || N % n_group) {
        PyErr_SetString(PyExc_ValueError, "N must be a positive multiple of n_group");
        goto done;
    }
    if (every < 1 || steps < 0 || step0 < 0 || s0 < 0) {
        PyErr_SetString(PyExc_ValueError, "every must be >= 1; steps, step0 and s0 >= 0");
        goto done;
    }
    if (model < 0 || model > 2) {
        PyErr_Format(PyExc_ValueError, "unknown model code %d", model);
        goto done;
    }
    if (!(r > 0 && isfinite(r) && vmax > 0 && isfinite(vmax) && dt > 0 && isfinite(dt) &&
          s_lim >= 0 && k_thr >= 0)) {
        PyErr_SetString(PyExc_ValueError, "r, vmax, dt must be finite and > 0; s_lim, k_thr >= 0");
        goto done;
    }
    if (steps > LLONG_MAX - step0) {
        PyErr_SetString(PyExc_ValueError, "step0 + steps overflows");
        goto done;
    }
    /* samples written: the k in [step0, step0 + steps) with (k + 1) % every == 0 */
    long long writes = (step0 + steps) / every - step0 / every;
    if (writes > (long long)(bop.shape[0] - s0)) {
        PyErr_Format(PyExc_ValueError, "out_p has %zd samples; this run writes %lld from %zd",
                     bop.shape[0], writes, s0);
        goto done;
    }
    Work w;
    if (work_init(&w, N, m) < 0) {
        PyErr_NoMemory();
        goto done;
    }
    idx s;
    Py_BEGIN_ALLOW_THREADS
    s = run_steps((double *)bp.buf, (double *)bv.buf, (const double *)bp0.buf, N, m, step0, steps,
                  every, n_group, r, vmax, s_lim, k_thr, dt, model, dense, (double *)bop.buf,
                  (double *)bov.buf, s0, &w);
    Py_END_ALLOW_THREADS
    work_free(&w);
    if (s < 0) {
        PyErr_NoMemory();
        goto done;
    }
    result = PyLong_FromSsize_t(s);
done:
    if (bp.obj) PyBuffer_Release(&bp);
    if (bv.obj) PyBuffer_Release(&bv);
    if (bp0.obj) PyBuffer_Release(&bp0);
    if (bop.obj) PyBuffer_Release(&bop);
    if (bov.obj) PyBuffer_Release(&bov);
    return result;
}

/* ---- the field law's model steps (flockctl.agent.law.FieldLaw._step_fused) ----
 *
 * The loop over the model steps of one control tick, the same operations in the same order on
 * every number as the Python fused loop (so the same results, tests/agent/test_law_fused.py):
 * Python's builtin min / max (the first argument unless the second compares less / greater: a
 * NaN first argument is kept), numpy's NaN-propagating maximum and clip, the neighbour sums of
 * ``.sum(axis=0)`` row after row from the first row. No number becomes an index. */

static inline double py_min(double a, double b) { return b < a ? b : a; }
static inline double py_max(double a, double b) { return b > a ? b : a; }
static inline double np_maximum(double a, double b)
{
    return isnan(a) ? a : (isnan(b) ? b : (a >= b ? a : b));
}
static inline double finite_or_0(double a) { return isfinite(a) ? a : 0.0; }
/* The Python loop's "non-finite -> 0, then scale the 2-vector to at most lim" (acceleration,
 * navigation term, command): sc = min(1, lim / max(|v|, 1e-300)). */
static inline void finite_clamped(double *x, double *y, double lim)
{
    const double a = finite_or_0(*x), b = finite_or_0(*y);
    const double sc = py_min(1.0, lim / py_max(sqrt(a * a + b * b), 1e-300));
    *x = a * sc;
    *y = b * sc;
}

typedef struct { /* the law's constants for one tick (the params tuple of field_steps) */
    double dt, r2, k_thr;
    int position;
    double gap_s, tether, kp, kx, kv, vmax, amax, nmax, cmax, nav_accel, cruise;
} FieldConsts;

typedef struct { /* the neighbour rows, (K, 2) / (K,) */
    idx k;
    const double *ref, *ref_t, *ref_vel;
    double *d0;                 /* pair: the pair offsets (in-out); global: p0_j - p0_own (in) */
    double *pt0, *plast;        /* pair only (in-out), else NULL */
    char *known, *seen, *changed;
    double *diff, *d2;          /* scratch (K, 2), (K,) */
    char *inr;                  /* scratch (K,) */
} FieldRows;

/* diff = nbr_ref - p, d2 = |diff|^2, inr = d2 <= r2 (false for NaN); the count in range. */
static idx field_rows(FieldRows *w, const double *nref, double px, double py, double r2)
{
    idx count = 0;
    for (idx i = 0; i < w->k; i++) {
        double dx = nref[2 * i] - px, dy = nref[2 * i + 1] - py;
        double d2 = dx * dx + dy * dy;
        w->diff[2 * i] = dx;
        w->diff[2 * i + 1] = dy;
        w->d2[i] = d2;
        w->inr[i] = d2 <= r2;
        count += w->inr[i];
    }
    return count;
}

/* The steps at ``times``; state (8,) = ref pos, ref vel, frame disp, frame vel (in-out). */
static void field_run(double *state, const double *times, idx nsteps, FieldRows *w,
                      double *nref, const double own[2], const double own0[2],
                      const double ash[2], const double td[2], const double guard[2], int kind,
                      const double cmd[2], const double c0[2], int has_t0, double t0_swarm,
                      double max_h, const FieldConsts *fc, double out[4], idx *count_out,
                      int *tether_out)
{
    const double dt = fc->dt, r2 = fc->r2, lim_f = fc->nav_accel * dt;
    const double mx = own[0], my = own[1];
    const int pair = w->pt0 != NULL;
    const idx k = w->k;
    double px = state[0], py = state[1], vx = state[2], vy = state[3];
    double fx = state[4], fy = state[5], fvx = state[6], fvy = state[7];
    double cx = 0.0, cy = 0.0, ax = 0.0, ay = 0.0;
    idx count = 0;
    int tether_any = 0;
    for (idx s = 0; s < nsteps; s++) {
        const double tk = times[s];
        const double *nbr_ref = w->ref;
        if (has_t0) { /* NeighbourArrays.ref_at(t0 + tk): ref + vel * clip(t - ref_t, 0, max_h) */
            const double ts = t0_swarm + tk;
            for (idx i = 0; i < k; i++) {
                double h = ts - w->ref_t[i];
                if (!isnan(h))
                    h = h < 0.0 ? 0.0 : (h > max_h ? max_h : h);
                nref[2 * i] = w->ref[2 * i] + w->ref_vel[2 * i] * h;
                nref[2 * i + 1] = w->ref[2 * i + 1] + w->ref_vel[2 * i + 1] * h;
            }
            nbr_ref = nref;
        }
        /* the frame (Steering.step -> frame_step): X at the step's start, V over it */
        const double x0x = fx - ash[0], x0y = fy - ash[1];
        double vdx = 0.0, vdy = 0.0;
        if (kind == 1) {
            vdx = cmd[0];
            vdy = cmd[1];
        } else if (kind == 2) {
            double ex = cmd[0] - (c0[0] + fx), ey = cmd[1] - (c0[1] + fy);
            ex = finite_or_0(ex);
            ey = finite_or_0(ey);
            const double dd = sqrt(ex * ex + ey * ey);
            const double h = 0.5 * fc->nav_accel * dt;
            const double brake = sqrt(h * h + 2.0 * fc->nav_accel * dd) - h;
            const double speed = py_min(py_min(fc->cruise, brake), dd / dt);
            const double sc = dd > 1e-9 ? speed / dd : 0.0;
            vdx = ex * sc;
            vdy = ey * sc;
        }
        {
            const double dvx = vdx - fvx, dvy = vdy - fvy;
            const double n = sqrt(dvx * dvx + dvy * dvy);
            const double sc = py_min(1.0, n > lim_f ? lim_f / n : 1.0);
            fvx = fvx + dvx * sc;
            fvy = fvy + dvy * sc;
            fx = fx + fvx * dt;
            fy = fy + fvy * dt;
        }
        const double dispx = x0x + td[0], dispy = x0y + td[1];
        /* the paper's acceleration at the reference (accel_agent), pair references first */
        const double t_eff = isnan(tk) ? INFINITY : tk;
        if (k)
            count = field_rows(w, nbr_ref, px, py, r2);
        if (k && pair) { /* PairReference.update, row by row */
            for (idx i = 0; i < k; i++) {
                if (!w->inr[i])
                    continue;
                if (!w->known[i] || tk - w->plast[i] > fc->gap_s + 1e-9) {
                    w->d0[2 * i] = w->diff[2 * i];
                    w->d0[2 * i + 1] = w->diff[2 * i + 1];
                    w->pt0[i] = tk;
                    w->known[i] = 1;
                    w->changed[i] = 1;
                }
                w->plast[i] = tk;
                w->seen[i] = 1;
            }
        }
        if (!(isfinite(px) && isfinite(py) && isfinite(vx) && isfinite(vy))) {
            /* as field_agent_step: a non-finite reference re-seeded at the measurement */
            px = mx;
            py = my;
            vx = vy = 0.0;
            if (k)
                count = field_rows(w, nbr_ref, px, py, r2);
        }
        if (!k)
            count = 0;
        if (count) {
            const double cnt = (double)count;
            double sdx = 0.0, sdy = 0.0, sux = 0.0, suy = 0.0, swx = 0.0, swy = 0.0;
            double wg = 0.0;
            if (!pair) {
                const double tt = py_max(t_eff, dt);
                wg = fc->position ? py_max(cnt / tt, fc->k_thr * cnt) : cnt / tt;
            }
            int first = 1;
            for (idx i = 0; i < k; i++) {
                if (!w->inr[i])
                    continue;
                const double dx = w->diff[2 * i], dy = w->diff[2 * i + 1];
                const double dist = np_maximum(sqrt(w->d2[i]), COINCIDENT_M);
                const double ux = dx / dist, uy = dy / dist;
                double ex = dx - w->d0[2 * i], ey = dy - w->d0[2 * i + 1];
                if (!(isfinite(ex) && isfinite(ey)))
                    ex = ey = 0.0;
                double wi = wg;
                if (pair) {
                    const double tt = np_maximum(tk - w->pt0[i], dt);
                    wi = fc->position ? np_maximum(cnt / tt, fc->k_thr * cnt) : cnt / tt;
                }
                const double wex = wi * ex, wey = wi * ey;
                if (first) {
                    sdx = dx, sdy = dy, sux = ux, suy = uy, swx = wex, swy = wey;
                    first = 0;
                } else {
                    sdx += dx, sdy += dy, sux += ux, suy += uy, swx += wex, swy += wey;
                }
            }
            ax = (sdx - cnt * sux) + swx;
            ay = (sdy - cnt * suy) + swy;
            finite_clamped(&ax, &ay, fc->amax);
        } else {
            ax = ay = 0.0;
        }
        /* navigation term (_nav_accel) */
        double ex = px - (own0[0] + finite_or_0(dispx)), ey = py - (own0[1] + finite_or_0(dispy));
        ex = py_min(py_max(finite_or_0(ex), -1e6), 1e6);
        ey = py_min(py_max(finite_or_0(ey), -1e6), 1e6);
        double nx = -fc->kx * ex - fc->kv * py_min(py_max(vx, -1e6), 1e6);
        double ny = -fc->kx * ey - fc->kv * py_min(py_max(vy, -1e6), 1e6);
        finite_clamped(&nx, &ny, fc->nmax);
        /* the paper's speed constraint, the reference's position in the moving frame */
        double wx = vx + (ax + nx) * dt, wy = vy + (ay + ny) * dt;
        wx = finite_or_0(wx);
        wy = finite_or_0(wy);
        {
            const double speed = py_max(sqrt(wx * wx + wy * wy), 1e-12);
            const double sc = fc->vmax * tanh(speed / fc->vmax) / speed;
            vx = wx * sc;
            vy = wy * sc;
        }
        const double migx = finite_or_0(fvx), migy = finite_or_0(fvy);
        px = px + (vx + migx) * dt;
        py = py + (vy + migy) * dt;
        /* tether and command (_tether_and_command) */
        ex = px - mx;
        ey = py - my;
        const double dist_t = sqrt(ex * ex + ey * ey);
        if (dist_t > fc->tether) {
            tether_any = 1;
            const double dm = py_max(dist_t, 1e-300);
            const double ux = ex / dm, uy = ey / dm;
            px = mx + ux * fc->tether;
            py = my + uy * fc->tether;
            const double outward = py_max(vx * ux + vy * uy, 0.0);
            vx = vx - outward * ux;
            vy = vy - outward * uy;
            ex = px - mx;
            ey = py - my;
        }
        cx = vx + migx + fc->kp * ex + guard[0];
        cy = vy + migy + fc->kp * ey + guard[1];
        finite_clamped(&cx, &cy, fc->cmax);
    }
    state[0] = px, state[1] = py, state[2] = vx, state[3] = vy;
    state[4] = fx, state[5] = fy, state[6] = fvx, state[7] = fvy;
    out[0] = cx, out[1] = cy, out[2] = ax, out[3] = ay;
    *count_out = count;
    *tether_out = tether_any;
}

/* A buffer of shape (k,) or (k, 2) (cols 0: one dimension). 0 or -1. */
static int rows_buffer(PyObject *obj, Py_buffer *view, const char *name, idx k, int cols,
                       int writable, int boolean)
{
    int rc = boolean ? get_typed_buffer(obj, view, name, 1, writable, "?", 1, "bool")
                     : get_buffer(obj, view, name, cols ? 2 : 1, writable);
    if (rc < 0)
        return -1;
    if (view->shape[0] != k || (cols && view->shape[1] != cols)) {
        PyErr_Format(PyExc_ValueError, "%s must have %zd rows%s", name, k, cols ? " of 2" : "");
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

PyDoc_STRVAR(field_steps_doc,
"field_steps(state, times, ref, ref_t, ref_vel, d0, pt0, plast, known, seen, changed, own, own0,\n"
"            anchor_shift, transit, guard, command, has_t0, t0_swarm, max_horizon, params)\n"
"--\n\n"
"The model steps at ``times`` (n,) of the field law's fused tick (FieldLaw._step_fused).\n"
"state (8,) float64, in-out: reference position, reference velocity, frame displacement, frame\n"
"velocity (2D each). Neighbour rows (K): ref, ref_vel (K, 2), ref_t (K,); d0 (K, 2): the pair\n"
"offsets (in-out) with pt0, plast (K,) float64 and known, seen, changed (K,) bool (in-out), or,\n"
"pt0 None (the global reference), p0_j - p0_own and the other four None. own, own0,\n"
"anchor_shift, transit, guard: (x, y); command: (kind, x, y, c0x, c0y), kind 0 station,\n"
"1 migrate (x, y), 2 goto (x, y) with the centroid c0. has_t0: extrapolate the references to\n"
"t0_swarm + t (at most max_horizon s), as NeighbourArrays.ref_at. params: (dt, r2 (the radius\n"
"squared), k_thr, position, gap_s, tether, kp, kx, kv, vmax, amax, nmax, cmax, nav_accel,\n"
"cruise). Returns the last step's\n"
"(cmd_x, cmd_y, acc_x, acc_y, n_in_range, tether_acted_in_any_step).\n"
"Use flockctl.agent.law.FieldLaw, which builds the arguments.");

static PyObject *ck_field_steps(PyObject *self, PyObject *args)
{
    PyObject *ostate, *otimes, *oref, *oref_t, *oref_vel, *od0, *opt0, *oplast, *oknown, *oseen,
        *ochanged;
    double own[2], own0[2], ash[2], td[2], guard[2], cmd[2], c0[2], t0_swarm, max_h;
    int kind, has_t0;
    FieldConsts fc;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOO(dd)(dd)(dd)(dd)(dd)(idddd)pdd(dddpddddddddddd):field_steps",
                          &ostate, &otimes, &oref, &oref_t, &oref_vel, &od0, &opt0, &oplast,
                          &oknown, &oseen, &ochanged, &own[0], &own[1], &own0[0], &own0[1],
                          &ash[0], &ash[1], &td[0], &td[1], &guard[0], &guard[1], &kind, &cmd[0],
                          &cmd[1], &c0[0], &c0[1], &has_t0, &t0_swarm, &max_h, &fc.dt, &fc.r2,
                          &fc.k_thr, &fc.position, &fc.gap_s, &fc.tether, &fc.kp, &fc.kx, &fc.kv,
                          &fc.vmax, &fc.amax, &fc.nmax, &fc.cmax, &fc.nav_accel, &fc.cruise))
        return NULL;
    Py_buffer bstate = {0}, btimes = {0}, bref = {0}, bref_t = {0}, bref_vel = {0}, bd0 = {0},
              bpt0 = {0}, bplast = {0}, bknown = {0}, bseen = {0}, bchanged = {0};
    PyObject *result = NULL;
    double *scratch = NULL;
    const int pair = opt0 != Py_None;
    if (get_buffer(ostate, &bstate, "state", 1, 1) < 0)
        goto done;
    if (bstate.shape[0] != 8) {
        PyErr_SetString(PyExc_ValueError, "state must be (8,)");
        goto done;
    }
    if (get_buffer(otimes, &btimes, "times", 1, 0) < 0)
        goto done;
    if (get_buffer(oref, &bref, "ref", 2, 0) < 0)
        goto done;
    const idx k = bref.shape[0];
    if (bref.shape[1] != 2) {
        PyErr_SetString(PyExc_ValueError, "ref must be (K, 2)");
        goto done;
    }
    if (rows_buffer(oref_t, &bref_t, "ref_t", k, 0, 0, 0) < 0 ||
        rows_buffer(oref_vel, &bref_vel, "ref_vel", k, 2, 0, 0) < 0 ||
        rows_buffer(od0, &bd0, "d0", k, 2, pair, 0) < 0)
        goto done;
    if (pair) {
        if (rows_buffer(opt0, &bpt0, "pt0", k, 0, 1, 0) < 0 ||
            rows_buffer(oplast, &bplast, "plast", k, 0, 1, 0) < 0 ||
            rows_buffer(oknown, &bknown, "known", k, 0, 1, 1) < 0 ||
            rows_buffer(oseen, &bseen, "seen", k, 0, 1, 1) < 0 ||
            rows_buffer(ochanged, &bchanged, "changed", k, 0, 1, 1) < 0)
            goto done;
    } else if (oplast != Py_None || oknown != Py_None || oseen != Py_None || ochanged != Py_None) {
        PyErr_SetString(PyExc_TypeError, "without pt0 (the global reference) plast, known, seen "
                        "and changed must be None");
        goto done;
    }
    if (kind < 0 || kind > 2) {
        PyErr_Format(PyExc_ValueError, "unknown command kind %d", kind);
        goto done;
    }
    if (!(fc.dt > 0 && isfinite(fc.dt) && fc.vmax > 0 && isfinite(fc.vmax))) {
        PyErr_SetString(PyExc_ValueError, "dt and vmax must be finite and > 0");
        goto done;
    }
    /* scratch: diff (K, 2), d2 (K,), the extrapolated references (K, 2), inr (K,) */
    scratch = alloc(6 * k + (k + 7) / 8 + 1, sizeof(double));
    if (scratch == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    FieldRows w = {k, (const double *)bref.buf, (const double *)bref_t.buf,
                   (const double *)bref_vel.buf, (double *)bd0.buf,
                   pair ? (double *)bpt0.buf : NULL, pair ? (double *)bplast.buf : NULL,
                   pair ? (char *)bknown.buf : NULL, pair ? (char *)bseen.buf : NULL,
                   pair ? (char *)bchanged.buf : NULL, scratch, scratch + 2 * k,
                   (char *)(scratch + 6 * k)};
    double out[4];
    idx count;
    int tether;
    field_run((double *)bstate.buf, (const double *)btimes.buf, btimes.shape[0], &w, scratch + 3 * k,
              own, own0, ash, td, guard, kind, cmd, c0, has_t0, t0_swarm, max_h, &fc, out, &count,
              &tether);
    result = Py_BuildValue("ddddnO", out[0], out[1], out[2], out[3], count,
                           tether ? Py_True : Py_False);
done:
    free(scratch);
    if (bstate.obj) PyBuffer_Release(&bstate);
    if (btimes.obj) PyBuffer_Release(&btimes);
    if (bref.obj) PyBuffer_Release(&bref);
    if (bref_t.obj) PyBuffer_Release(&bref_t);
    if (bref_vel.obj) PyBuffer_Release(&bref_vel);
    if (bd0.obj) PyBuffer_Release(&bd0);
    if (bpt0.obj) PyBuffer_Release(&bpt0);
    if (bplast.obj) PyBuffer_Release(&bplast);
    if (bknown.obj) PyBuffer_Release(&bknown);
    if (bseen.obj) PyBuffer_Release(&bseen);
    if (bchanged.obj) PyBuffer_Release(&bchanged);
    return result;
}

/* ---- every sample's metrics (flockctl.model.metrics.flock_metrics_series) ----
 *
 * The dense form of ``flock_metrics_series`` (every pair of a sample), one sample at a time: the
 * same pairs (each d2 summed over the components in order, as the numpy form's ``D[:, 0] *
 * D[:, 0] + ...``, compared with the same r^2 and collision^2, computed by the caller), so the
 * counts, the union, the collisions and the minimum separation are the numpy form's exactly; the
 * sums (gamma, the means) are taken in another order and agree to rounding
 * (tests/model/test_ckernel.py); so does a 3-D speed (numpy's einsum adds the squares in its own
 * order), which can put a speed within rounding of the 1e-12 cut-off on the other side of it.
 * Finite input only (the caller sends non-finite samples to numpy). */

enum { MC_GAMMA, MC_MINSEP, MC_NMEAN, MC_NMIN, MC_NMAX, MC_VDISP, MC_UNION, MC_COLL, MC_COH,
       MC_SPEED, MC_COLS }; /* the order of flockctl.model.metrics.METRIC_COLUMNS */

static idx uf_root(idx *parent, idx x)
{
    while (parent[x] != x) {
        parent[x] = parent[parent[x]]; /* path halving */
        x = parent[x];
    }
    return x;
}

typedef struct { /* the per-agent work arrays of one sample */
    double *unit, *speed, *per;
    idx *cnt, *parent, *size;
} MetricsWork;

static ALWAYS_INLINE void metrics_sample_m(const double *p, const double *v, idx n, const idx m,
                                            double r2, double c2, MetricsWork *w, double *out)
{
    double *unit = w->unit, *speed = w->speed, *per = w->per;
    idx *cnt = w->cnt, *parent = w->parent, *size = w->size;
    double vmean[MAXDIM] = {0}, cen[MAXDIM] = {0};
    for (idx i = 0; i < n; i++) {
        double s2 = 0.0;
        for (idx c = 0; c < m; c++) {
            s2 += v[i * m + c] * v[i * m + c];
            vmean[c] += v[i * m + c];
            cen[c] += p[i * m + c];
        }
        const double sp = sqrt(s2);
        const double den = sp > 1e-12 ? sp : INFINITY; /* a zero velocity: cosine 0 */
        speed[i] = sp;
        for (idx c = 0; c < m; c++)
            unit[i * m + c] = v[i * m + c] / den;
        per[i] = 0.0, cnt[i] = 0, parent[i] = i, size[i] = 0;
    }
    double best = INFINITY;
    long long coll = 0;
    for (idx i = 0; i < n; i++) {
        const double *pi = p + i * m, *ui = unit + i * m;
        for (idx j = i + 1; j < n; j++) {
            const double *pj = p + j * m;
            double d2 = 0.0;
            for (idx c = 0; c < m; c++) {
                const double d = pj[c] - pi[c];
                d2 += d * d;
            }
            if (d2 < best)
                best = d2;
            if (d2 < c2)
                coll++;
            if (d2 <= r2) {
                const double *uj = unit + j * m;
                double cs = 0.0;
                for (idx c = 0; c < m; c++)
                    cs += ui[c] * uj[c];
                per[i] += cs, per[j] += cs;
                cnt[i]++, cnt[j]++;
                const idx a = uf_root(parent, i), b = uf_root(parent, j);
                if (a != b) {
                    if (a < b) parent[b] = a;
                    else parent[a] = b;
                }
            }
        }
    }
    double g = 0.0, nsum = 0.0, vdisp = 0.0, coh = 0.0, ssum = 0.0;
    idx has = 0, nmin = cnt[0], nmax = cnt[0], big = 0;
    for (idx c = 0; c < m; c++)
        vmean[c] /= (double)n, cen[c] /= (double)n;
    for (idx i = 0; i < n; i++) {
        if (cnt[i] > 0) {
            g += per[i] / (double)cnt[i];
            has++;
        }
        nsum += (double)cnt[i];
        if (cnt[i] < nmin) nmin = cnt[i];
        if (cnt[i] > nmax) nmax = cnt[i];
        double dv = 0.0, dp = 0.0;
        for (idx c = 0; c < m; c++) {
            const double a = v[i * m + c] - vmean[c], b = p[i * m + c] - cen[c];
            dv += a * a, dp += b * b;
        }
        vdisp += sqrt(dv);
        dp = sqrt(dp);
        if (dp > coh) coh = dp;
        ssum += speed[i];
        const idx root = uf_root(parent, i);
        if (++size[root] > big) big = size[root];
    }
    out[MC_GAMMA] = has ? g / (double)has : NAN;
    out[MC_MINSEP] = sqrt(best);
    out[MC_NMEAN] = nsum / (double)n;
    out[MC_NMIN] = (double)nmin;
    out[MC_NMAX] = (double)nmax;
    out[MC_VDISP] = vdisp / (double)n;
    out[MC_UNION] = (double)big / (double)n;
    out[MC_COLL] = (double)coll;
    out[MC_COH] = coh;
    out[MC_SPEED] = ssum / (double)n;
}

static void metrics_sample(const double *p, const double *v, idx n, idx m, double r2, double c2,
                           MetricsWork *w, double *out)
{
    if (m == 2)
        metrics_sample_m(p, v, n, 2, r2, c2, w, out);
    else
        metrics_sample_m(p, v, n, 3, r2, c2, w, out);
}

PyDoc_STRVAR(metrics_series_doc,
"metrics_series(pos, vel, out, r2, c2)\n"
"--\n\n"
"Every sample's metrics of a run: pos, vel (T, N, m) float64 (N >= 2, m = 2 or 3, finite),\n"
"out (T, 10) float64 written in METRIC_COLUMNS order; r2 the neighbour radius squared, c2 the\n"
"collision distance squared. Every pair of each sample.\n"
"Use flockctl.ckernel.flock_metrics_series, which checks the input and allocates out.");

static PyObject *ck_metrics_series(PyObject *self, PyObject *args)
{
    PyObject *opos, *ovel, *oout;
    double r2, c2;
    if (!PyArg_ParseTuple(args, "OOOdd:metrics_series", &opos, &ovel, &oout, &r2, &c2))
        return NULL;
    Py_buffer bpos = {0}, bvel = {0}, bout = {0};
    PyObject *result = NULL;
    MetricsWork w = {0};
    if (get_buffer(opos, &bpos, "pos", 3, 0) < 0)
        goto done;
    if (get_buffer(ovel, &bvel, "vel", 3, 0) < 0)
        goto done;
    if (get_buffer(oout, &bout, "out", 2, 1) < 0)
        goto done;
    const idx T = bpos.shape[0], n = bpos.shape[1], m = bpos.shape[2];
    if ((m != 2 && m != 3) || n < 2) {
        PyErr_Format(PyExc_ValueError, "pos must be (T, N, 2) or (T, N, 3) with N >= 2, got "
                     "(%zd, %zd, %zd)", T, n, m);
        goto done;
    }
    if (bvel.shape[0] != T || bvel.shape[1] != n || bvel.shape[2] != m) {
        PyErr_SetString(PyExc_ValueError, "pos and vel must have the same shape (T, N, m)");
        goto done;
    }
    if (bout.shape[0] != T || bout.shape[1] != MC_COLS) {
        PyErr_Format(PyExc_ValueError, "out must be (T, %d)", (int)MC_COLS);
        goto done;
    }
    if (!(r2 >= 0 && c2 >= 0)) {
        PyErr_SetString(PyExc_ValueError, "r2 and c2 must be >= 0");
        goto done;
    }
    if (T == 0) { /* nothing to write (and no work arrays for a shape no buffer backs) */
        result = Py_None;
        Py_INCREF(result);
        goto done;
    }
    w.unit = alloc(n * m, sizeof(double));
    w.speed = alloc(n, sizeof(double));
    w.per = alloc(n, sizeof(double));
    w.cnt = alloc(n, sizeof(idx));
    w.parent = alloc(n, sizeof(idx));
    w.size = alloc(n, sizeof(idx));
    if (!(w.unit && w.speed && w.per && w.cnt && w.parent && w.size)) {
        PyErr_NoMemory();
        goto done;
    }
    const double *pos = (const double *)bpos.buf, *vel = (const double *)bvel.buf;
    double *out = (double *)bout.buf;
    Py_BEGIN_ALLOW_THREADS
    for (idx t = 0; t < T; t++)
        metrics_sample(pos + t * n * m, vel + t * n * m, n, m, r2, c2, &w, out + t * MC_COLS);
    Py_END_ALLOW_THREADS
    result = Py_None;
    Py_INCREF(result);
done:
    free(w.unit), free(w.speed), free(w.per), free(w.cnt), free(w.parent), free(w.size);
    if (bpos.obj) PyBuffer_Release(&bpos);
    if (bvel.obj) PyBuffer_Release(&bvel);
    if (bout.obj) PyBuffer_Release(&bout);
    return result;
}

static PyMethodDef methods[] = {
    {"run", ck_run, METH_VARARGS, run_doc},
    {"field_steps", ck_field_steps, METH_VARARGS, field_steps_doc},
    {"metrics_series", ck_metrics_series, METH_VARARGS, metrics_series_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "flockctl._ckernel",
    "The ideal-path integrator of flockctl.fast, its metrics series and the field law's model\n"
    "steps, compiled ahead of time (see flockctl.ckernel).",
    -1, methods,
};

PyMODINIT_FUNC PyInit__ckernel(void)
{
    return PyModule_Create(&module);
}
