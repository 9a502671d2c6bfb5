/* The runtime's update step in C: observer (fused measurement update and prediction), law of
 * the active window, clamp. Python keeps the loop, the design, supervision and logging; this is
 * the arithmetic of controller.runtime.core.PythonCore, which the tests hold it to.
 *
 *   step(M, z, K, limit, v_raw, v_out[, readings, v_held]) -> over
 *
 * M (S, S+p+m), z (S+p+m) = [x, y, v_held], K (m, S) of the window, limit (m,), v_raw (m,),
 * v_out (m,): all C-contiguous float64. With ``readings`` (p floats) and ``v_held`` (m floats),
 * any sequences, first writes them into z[S:] (what the caller would do with two numpy slice
 * assignments, at a fraction of their cost). Writes x+ = M z into z[:S], v_raw = -K x+, v_out =
 * v_raw clamped to +-limit (NaN to 0 V), and returns whether anything was clamped. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define MAX_STATES 512

static int get(PyObject *o, Py_buffer *b, int writable, const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(o, b, flags) != 0) return -1;
    if (b->itemsize != 8 || b->format == NULL || strcmp(b->format, "d") != 0) {
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous float64 array", name);
        PyBuffer_Release(b);
        return -1;
    }
    return 0;
}

static double *z_of(Py_buffer *b) { return (double *)b->buf; }

/* n floats of sequence o into dst; -1 (exception set) when o is not n numbers. */
static int fill(double *dst, Py_ssize_t n, PyObject *o, const char *name) {
    PyObject *f = PySequence_Fast(o, name);
    if (f == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(f) != n) {
        PyErr_Format(PyExc_ValueError, "%s must have %zd values, got %zd", name, n, PySequence_Fast_GET_SIZE(f));
        Py_DECREF(f);
        return -1;
    }
    PyObject **items = PySequence_Fast_ITEMS(f);
    for (Py_ssize_t i = 0; i < n; i++) {
        double v = PyFloat_AsDouble(items[i]);
        if (v == -1.0 && PyErr_Occurred()) { Py_DECREF(f); return -1; }
        dst[i] = v;
    }
    Py_DECREF(f);
    return 0;
}

static PyObject *step(PyObject *self, PyObject *args) {
    PyObject *oM, *oz, *oK, *ol, *or_, *ov, *oy = NULL, *oh = NULL;
    if (!PyArg_ParseTuple(args, "OOOOOO|OO", &oM, &oz, &oK, &ol, &or_, &ov, &oy, &oh)) return NULL;
    if ((oy == NULL) != (oh == NULL)) {
        PyErr_SetString(PyExc_TypeError, "readings and v_held go together");
        return NULL;
    }
    Py_buffer bM, bz, bK, bl, br, bv;
    if (get(oM, &bM, 0, "M")) return NULL;
    if (get(oz, &bz, 1, "z")) { PyBuffer_Release(&bM); return NULL; }
    if (get(oK, &bK, 0, "K")) { PyBuffer_Release(&bM); PyBuffer_Release(&bz); return NULL; }
    if (get(ol, &bl, 0, "limit")) { PyBuffer_Release(&bM); PyBuffer_Release(&bz); PyBuffer_Release(&bK); return NULL; }
    if (get(or_, &br, 1, "v_raw")) {
        PyBuffer_Release(&bM); PyBuffer_Release(&bz); PyBuffer_Release(&bK); PyBuffer_Release(&bl); return NULL;
    }
    if (get(ov, &bv, 1, "v_out")) {
        PyBuffer_Release(&bM); PyBuffer_Release(&bz); PyBuffer_Release(&bK); PyBuffer_Release(&bl);
        PyBuffer_Release(&br); return NULL;
    }
    PyObject *result = NULL;
    Py_ssize_t N = bz.len / 8, m = bl.len / 8;
    Py_ssize_t S = (m > 0 && bK.len / 8 % m == 0) ? bK.len / 8 / m : -1;
    if (S <= 0 || S > MAX_STATES || bM.len / 8 != S * N || N < S + m || br.len / 8 != m || bv.len / 8 != m) {
        PyErr_SetString(PyExc_ValueError, "inconsistent shapes: M (S, N), z (N,), K (m, S), limit, v_raw, v_out (m,)");
        goto done;
    }
    if (oy != NULL && (fill(z_of(&bz) + S, N - S - m, oy, "readings") || fill(z_of(&bz) + N - m, m, oh, "v_held")))
        goto done;
    {
        const double *M = bM.buf, *K = bK.buf, *lim = bl.buf;
        double *z = bz.buf, *vr = br.buf, *vo = bv.buf;
        double x[MAX_STATES];
        for (Py_ssize_t i = 0; i < S; i++) {
            const double *row = M + i * N;
            double acc = 0.0;
            for (Py_ssize_t j = 0; j < N; j++) acc += row[j] * z[j];
            x[i] = acc;
        }
        memcpy(z, x, (size_t)S * sizeof(double));
        int over = 0;
        for (Py_ssize_t a = 0; a < m; a++) {
            const double *row = K + a * S;
            double acc = 0.0;
            for (Py_ssize_t i = 0; i < S; i++) acc += row[i] * x[i];
            double v = -acc;
            vr[a] = v;
            if (!(v >= -lim[a] && v <= lim[a])) { /* also NaN */
                over = 1;
                v = isnan(v) ? 0.0 : (v > 0 ? lim[a] : -lim[a]);
            }
            vo[a] = v;
        }
        result = PyBool_FromLong(over);
    }
done:
    PyBuffer_Release(&bM); PyBuffer_Release(&bz); PyBuffer_Release(&bK);
    PyBuffer_Release(&bl); PyBuffer_Release(&br); PyBuffer_Release(&bv);
    return result;
}

static PyMethodDef methods[] = {
    {"step", step, METH_VARARGS,
     "step(M, z, K, limit, v_raw, v_out[, readings, v_held]) -> over: observer, law, clamp"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_core", "The runtime's update step in C.", -1, methods};

/* API 2: step() takes readings and v_held. controller.runtime.core refuses an older build (stale .so). */
PyMODINIT_FUNC PyInit__core(void) {
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && PyModule_AddIntConstant(m, "API", 2) != 0) { Py_DECREF(m); return NULL; }
    return m;
}
