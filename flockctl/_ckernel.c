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
static int neighbours(const double *p, idx m, idx lo, idx hi, double r, int dense, Work *w)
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
static void step(double *p, double *v, const double *p0, idx N, idx m, double t, double vmax,
                 double s_lim, double k_thr, double dt, int model, Work *w)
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

/* Get a float64, C-contiguous buffer of ``ndim`` dimensions; writable if asked. 0 or -1. */
static int get_buffer(PyObject *obj, Py_buffer *view, const char *name, int ndim, int writable)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_ValueError, "%s must be a %sC-contiguous float64 array", name,
                     writable ? "writable " : "");
        return -1;
    }
    const char *f = view->format ? view->format : "B";
    if (f[0] == '=' || f[0] == '<' || f[0] == '@')
        f++;
    if (view->itemsize != 8 || strcmp(f, "d") != 0) {
        PyErr_Format(PyExc_ValueError, "%s must be float64, got format %s", name,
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

static PyMethodDef methods[] = {
    {"run", ck_run, METH_VARARGS, run_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "flockctl._ckernel",
    "The ideal-path integrator of flockctl.fast compiled ahead of time (see flockctl.ckernel).",
    -1, methods,
};

PyMODINIT_FUNC PyInit__ckernel(void)
{
    return PyModule_Create(&module);
}
