/* The plant's two compiled kernels ahead of time, in C: `integrate` (hil_sim/plant/_kernel.py) and
 * `link_depths` (hil_sim/plant/collision.py), line for line the numba code, in the same operation order
 * and with the same libm functions (sin, cos, sqrt, hypot, fabs), so that both give the same bits. Built
 * at install time by setup.py (optional: without a C compiler the plant uses the numba kernels); built
 * with -O2 -ffp-contract=off and no fast-math (no fused multiply-add, no reassociation), which is what
 * numba's LLVM does without fastmath, and linked against libm (setup.py). Both compilers turn a sin and a
 * cos of the same angle into one sincos call (glibc's gives sin's and cos's bits).
 *
 * The arrays come in through the buffer protocol (no numpy headers needed to build): each is checked to
 * be C-contiguous, of the item type and of the size the kernel indexes, so a wrong argument is a Python
 * exception naming it, never a write out of bounds. Keep this file in step with the two numba files: the
 * tests compare the kernels bit for bit (tests/test_plant_backends.py).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

typedef struct {
    Py_buffer view[32];
    int n;
} Bufs;

static void release_all(Bufs *b) {
    for (int k = 0; k < b->n; k++) PyBuffer_Release(&b->view[k]);
    b->n = 0;
}

/* The buffer of `obj` (argument `name`): C-contiguous, items of type `code` ('d' float64, '?' bool),
 * `count` of them; writable if `rw`. NULL with a Python exception otherwise. */
static void *get_buf(Bufs *b, PyObject *obj, const char *name, char code, Py_ssize_t count, int rw) {
    Py_buffer *v = &b->view[b->n];
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (rw ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, v, flags) != 0) {
        PyErr_Format(PyExc_TypeError, "_ckernel: argument %s must be a C-contiguous %sarray of %s",
                     name, rw ? "writable " : "", code == 'd' ? "float64" : "bool");
        return NULL;
    }
    b->n++;
    const char *f = v->format ? v->format : "B";
    size_t fl = strlen(f);
    Py_ssize_t isz = code == 'd' ? 8 : 1;
    if (fl == 0 || f[fl - 1] != code || (fl == 2 && f[0] != '<' && f[0] != '=' && f[0] != '@') || fl > 2 ||
        v->itemsize != isz) {
        PyErr_Format(PyExc_TypeError, "_ckernel: argument %s must hold %s, got format '%s'", name,
                     code == 'd' ? "float64" : "bool", f);
        return NULL;
    }
    if (v->len != count * isz) {
        PyErr_Format(PyExc_ValueError, "_ckernel: argument %s must have %zd items, got %zd", name, count,
                     v->len / isz);
        return NULL;
    }
    return v->buf;
}

/* min(a, b) and max(a, b) as numba lowers Python's: b if b < a (b > a) else a */
static inline double min2(double a, double b) { return b < a ? b : a; }
static inline double max2(double a, double b) { return b > a ? b : a; }

/* ------------------------------------------------------------------------------------- integrate */

/* x = A^-1 b for a 3x3 system (Gaussian elimination with partial pivoting); A, b are scratch. */
static void solve3(double A[3][3], double b[3], double x[3]) {
    for (int c = 0; c < 3; c++) {
        int p = c;
        for (int r = c + 1; r < 3; r++)
            if (fabs(A[r][c]) > fabs(A[p][c])) p = r;
        if (p != c) {
            for (int k = 0; k < 3; k++) {
                double t = A[c][k];
                A[c][k] = A[p][k];
                A[p][k] = t;
            }
            double t = b[c];
            b[c] = b[p];
            b[p] = t;
        }
        for (int r = c + 1; r < 3; r++) {
            double f = A[r][c] / A[c][c];
            for (int k = c; k < 3; k++) A[r][k] -= f * A[c][k];
            b[r] -= f * b[c];
        }
    }
    for (int r = 2; r >= 0; r--) {
        double s = b[r];
        for (int k = r + 1; k < 3; k++) s -= A[r][k] * x[k];
        x[r] = s / A[r][r];
    }
}

static void constrained(double A[3][3], const double rhs_mov[3], const double rhs_stat[3],
                        const unsigned char *stuck, double h, double x[3], double lam[3]) {
    double Am[3][3], b[3];
    for (int r = 0; r < 3; r++) {
        if (stuck[r]) {
            for (int k = 0; k < 3; k++) Am[r][k] = k == r ? 1.0 : 0.0;
            b[r] = 0.0;
        } else {
            for (int k = 0; k < 3; k++) Am[r][k] = A[r][k];
            b[r] = rhs_mov[r];
        }
    }
    solve3(Am, b, x);
    for (int r = 0; r < 3; r++) {
        if (stuck[r]) {
            double s = -rhs_stat[r];
            for (int k = 0; k < 3; k++) s += A[r][k] * x[k];
            lam[r] = s / h;
        } else {
            lam[r] = 0.0;
        }
    }
}

#define N_INTEGRATE_ARGS 44

static PyObject *integrate(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != N_INTEGRATE_ARGS) {
        PyErr_Format(PyExc_TypeError, "_ckernel.integrate: takes %d arguments, got %zd", N_INTEGRATE_ARGS,
                     nargs);
        return NULL;
    }
    /* the scalars (positions as in _kernel.integrate's signature) */
    long n_sub = PyLong_AsLong(args[0]);
    double h = PyFloat_AsDouble(args[1]);
    double lag = PyFloat_AsDouble(args[2]);
    double link_m = PyFloat_AsDouble(args[3]);
    int rigid = PyObject_IsTrue(args[16]);
    double viscous = PyFloat_AsDouble(args[19]);
    int g_on = PyObject_IsTrue(args[20]);
    double coul = PyFloat_AsDouble(args[23]);
    double slip_Nm = PyFloat_AsDouble(args[24]);
    double breakaway = PyFloat_AsDouble(args[25]);
    int has_obj = PyObject_IsTrue(args[26]);
    long shape = PyLong_AsLong(args[27]);
    double obj_mass = PyFloat_AsDouble(args[29]);
    double obj_inertia = PyFloat_AsDouble(args[30]);
    double kn = PyFloat_AsDouble(args[39]);
    double cn = PyFloat_AsDouble(args[40]);
    double kt = PyFloat_AsDouble(args[41]);
    double ct = PyFloat_AsDouble(args[42]);
    double mu = PyFloat_AsDouble(args[43]);
    if (PyErr_Occurred()) return NULL;

    Bufs B;
    B.n = 0;
    /* q's length gives n */
    Py_buffer qv;
    if (PyObject_GetBuffer(args[4], &qv, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) != 0) {
        PyErr_SetString(PyExc_TypeError, "_ckernel: argument q must be a C-contiguous writable array of float64");
        return NULL;
    }
    Py_ssize_t n = qv.len / 24;
    PyBuffer_Release(&qv);
    Py_ssize_t n3 = 3 * n, n2 = 2 * n;
    double *q = get_buf(&B, args[4], "q", 'd', n3, 1);
    double *qd = q ? get_buf(&B, args[5], "qd", 'd', n3, 1) : NULL;
    double *tau_act = qd ? get_buf(&B, args[6], "tau_act", 'd', n3, 1) : NULL;
    double *tau_cmd = tau_act ? get_buf(&B, args[7], "tau_cmd", 'd', n3, 0) : NULL;
    unsigned char *seized = tau_cmd ? get_buf(&B, args[8], "seized", '?', n3, 0) : NULL;
    unsigned char *stuck = seized ? get_buf(&B, args[9], "stuck", '?', n3, 1) : NULL;
    double *break_dir = stuck ? get_buf(&B, args[10], "break_dir", 'd', n3, 1) : NULL;
    double *base_pos = break_dir ? get_buf(&B, args[11], "base_pos", 'd', n2, 0) : NULL;
    double *base_R = base_pos ? get_buf(&B, args[12], "base_R", 'd', 4 * n, 0) : NULL;
    double *hmat = base_R ? get_buf(&B, args[13], "hmat", 'd', 9, 0) : NULL;
    double *rotor = hmat ? get_buf(&B, args[14], "rotor", 'd', 3, 0) : NULL;
    double *gcoef = rotor ? get_buf(&B, args[15], "gcoef", 'd', 3, 0) : NULL;
    double *diag_M = gcoef ? get_buf(&B, args[17], "diag_M", 'd', 3, 0) : NULL;
    double *diag_C = diag_M ? get_buf(&B, args[18], "diag_C", 'd', 3, 0) : NULL;
    double *g_f = diag_C ? get_buf(&B, args[21], "g_f", 'd', n2, 0) : NULL;
    double *g_w = g_f ? get_buf(&B, args[22], "g_w", 'd', 2, 0) : NULL;
    double *size = g_w ? get_buf(&B, args[28], "size", 'd', 2, 0) : NULL;
    double *obj_pose = size ? get_buf(&B, args[31], "obj_pose", 'd', 3, 1) : NULL;
    double *obj_vel = obj_pose ? get_buf(&B, args[32], "obj_vel", 'd', 3, 1) : NULL;
    double *anchor_b = obj_vel ? get_buf(&B, args[33], "anchor_b", 'd', n2, 1) : NULL;
    unsigned char *active = anchor_b ? get_buf(&B, args[34], "active", '?', n, 1) : NULL;
    unsigned char *slipped = active ? get_buf(&B, args[35], "slipped", '?', n, 1) : NULL;
    double *f_on_finger = slipped ? get_buf(&B, args[36], "f_on_finger", 'd', n2, 1) : NULL;
    double *fn_out = f_on_finger ? get_buf(&B, args[37], "fn_out", 'd', n, 1) : NULL;
    double *ft_out = fn_out ? get_buf(&B, args[38], "ft_out", 'd', n, 1) : NULL;
    if (!ft_out) {
        release_all(&B);
        return NULL;
    }

    double phi[3], phid[3], sn[3], cs[3], J[2][3], M[3][3], A[3][3], Hm[3][3], Cp[3][3];
    double bias[3], base_rhs[3], rhs_mov[3], kin[3], limit[3], sgn[3], x[3], lam[3];
    for (long s_ = 0; s_ < n_sub; s_++) {
        double px = obj_pose[0], py = obj_pose[1], th = obj_pose[2];
        double cth = cos(th), sth = sin(th);
        double fx_tot = 0.0, fy_tot = 0.0, m_tot = 0.0;
        for (Py_ssize_t i = 0; i < n; i++) {
            double *qi = q + 3 * i, *qdi = qd + 3 * i, *tai = tau_act + 3 * i;
            const double *tci = tau_cmd + 3 * i;
            const unsigned char *sei = seized + 3 * i;
            unsigned char *sti = stuck + 3 * i;
            double *bdi = break_dir + 3 * i;
            for (int j = 0; j < 3; j++) tai[j] += (tci[j] - tai[j]) * lag;
            double a = 0.0, ad = 0.0;
            for (int j = 0; j < 3; j++) {
                a += qi[j];
                ad += qdi[j];
                phi[j] = a;
                phid[j] = ad;
                sn[j] = sin(a);
                cs[j] = cos(a);
            }
            double sc = 0.0, ss = 0.0;
            for (int j = 2; j >= 0; j--) {
                sc += cs[j];
                ss += sn[j];
                J[0][j] = link_m * sc;
                J[1][j] = -link_m * ss;
            }
            for (int j = 0; j < 3; j++) bias[j] = 0.0;
            if (has_obj) {
                double tfx = link_m * (sn[0] + sn[1] + sn[2]);
                double tfy = link_m * (cs[0] + cs[1] + cs[2]);
                const double *R = base_R + 4 * i; /* R[0,0] R[0,1] R[1,0] R[1,1] */
                double tx = base_pos[2 * i] + R[0] * tfx + R[1] * tfy;
                double ty = base_pos[2 * i + 1] + R[2] * tfx + R[3] * tfy;
                double vfx = J[0][0] * qdi[0] + J[0][1] * qdi[1] + J[0][2] * qdi[2];
                double vfy = J[1][0] * qdi[0] + J[1][1] * qdi[1] + J[1][2] * qdi[2];
                double vwx = R[0] * vfx + R[1] * vfy;
                double vwy = R[2] * vfx + R[3] * vfy;
                double dx = tx - px;
                double dy = ty - py;
                double nx, ny, depth;
                /* penetration and outward normal */
                if (shape == 0) {
                    double r = sqrt(dx * dx + dy * dy);
                    if (r > 0.0) {
                        nx = dx / r;
                        ny = dy / r;
                    } else {
                        nx = 1.0;
                        ny = 0.0;
                    }
                    depth = size[0] - r;
                } else {
                    double bx = cth * dx + sth * dy;
                    double by = -sth * dx + cth * dy;
                    double ha = size[0], hb = size[1];
                    double pxx = ha - fabs(bx);
                    double pyy = hb - fabs(by);
                    double nbx, nby;
                    if (pxx > 0.0 && pyy > 0.0) {
                        if (pxx < pyy) {
                            nbx = bx >= 0.0 ? 1.0 : -1.0;
                            nby = 0.0;
                            depth = pxx;
                        } else {
                            nbx = 0.0;
                            nby = by >= 0.0 ? 1.0 : -1.0;
                            depth = pyy;
                        }
                    } else {
                        /* min(max(b, -h), h) as numba's (Python's) max and min pick */
                        double clx = min2(max2(bx, -ha), ha);
                        double cly = min2(max2(by, -hb), hb);
                        double ox = bx - clx;
                        double oy = by - cly;
                        double dist = sqrt(ox * ox + oy * oy);
                        double sd = dist > 0.0 ? dist : 1.0;
                        nbx = ox / sd;
                        nby = oy / sd;
                        depth = -dist;
                    }
                    nx = cth * nbx - sth * nby;
                    ny = sth * nbx + cth * nby;
                }
                double w = obj_vel[2];
                double rvx = vwx - (obj_vel[0] - w * dy);
                double rvy = vwy - (obj_vel[1] + w * dx);
                int is_active = depth > 0.0;
                double vn = rvx * nx + rvy * ny;
                double fn = 0.0;
                if (is_active) {
                    fn = kn * depth - cn * vn;
                    if (fn < 0.0) fn = 0.0;
                }
                double *ab = anchor_b + 2 * i;
                double awx, awy;
                if (is_active && active[i]) {
                    awx = px + cth * ab[0] - sth * ab[1];
                    awy = py + sth * ab[0] + cth * ab[1];
                } else {
                    awx = tx;
                    awy = ty;
                }
                double ux = tx - awx;
                double uy = ty - awy;
                double un = ux * nx + uy * ny;
                double utx = ux - un * nx;
                double uty = uy - un * ny;
                double vtx = rvx - vn * nx;
                double vty = rvy - vn * ny;
                double ftx = -kt * utx - ct * vtx;
                double fty = -kt * uty - ct * vty;
                double ftm = sqrt(ftx * ftx + fty * fty);
                double cap = mu * fn;
                int slipping = is_active && ftm > cap;
                if (slipping) {
                    double sc2 = cap / (ftm > 0.0 ? ftm : 1.0);
                    ftx *= sc2;
                    fty *= sc2;
                }
                if (!is_active) {
                    ftx = 0.0;
                    fty = 0.0;
                }
                if (slipping) {
                    awx = tx + ftx / kt;
                    awy = ty + fty / kt;
                }
                double adx = awx - px;
                double ady = awy - py;
                ab[0] = cth * adx + sth * ady;
                ab[1] = -sth * adx + cth * ady;
                active[i] = (unsigned char)is_active;
                if (slipping) slipped[i] = 1;
                double fox = fn * nx + ftx;
                double foy = fn * ny + fty;
                f_on_finger[2 * i] = fox;
                f_on_finger[2 * i + 1] = foy;
                fn_out[i] = fn;
                ft_out[i] = sqrt(ftx * ftx + fty * fty);
                /* the tip pushes the object with -fo; in the finger frame R^T(-fo) */
                double ffx = -(R[0] * fox + R[2] * foy);
                double ffy = -(R[1] * fox + R[3] * foy);
                for (int j = 0; j < 3; j++) bias[j] = J[0][j] * ffx + J[1][j] * ffy;
                fx_tot -= fox;
                fy_tot -= foy;
                m_tot += dx * (-foy) - dy * (-fox);
            }
            if (rigid) {
                for (int a_ = 0; a_ < 3; a_++) {
                    for (int b_ = 0; b_ < 3; b_++) {
                        double d = phi[a_] - phi[b_];
                        Hm[a_][b_] = hmat[3 * a_ + b_] * cos(d);
                        Cp[a_][b_] = hmat[3 * a_ + b_] * sin(d) * phid[b_];
                    }
                }
                /* S^T X S: reverse cumulative sums over both indices */
                for (int r = 0; r < 3; r++) {
                    for (int c = 1; c >= 0; c--) {
                        Hm[r][c] += Hm[r][c + 1];
                        Cp[r][c] += Cp[r][c + 1];
                    }
                }
                for (int r = 1; r >= 0; r--) {
                    for (int c = 0; c < 3; c++) {
                        Hm[r][c] += Hm[r + 1][c];
                        Cp[r][c] += Cp[r + 1][c];
                    }
                }
                for (int r = 0; r < 3; r++) {
                    for (int c = 0; c < 3; c++) {
                        M[r][c] = Hm[r][c] + (r == c ? rotor[r] : 0.0);
                        A[r][c] = M[r][c] + h * Cp[r][c] + (r == c ? h * viscous : 0.0);
                    }
                }
            } else {
                for (int r = 0; r < 3; r++) {
                    for (int c = 0; c < 3; c++) {
                        M[r][c] = r == c ? diag_M[r] : 0.0;
                        A[r][c] = M[r][c] + (r == c ? h * diag_C[r] : 0.0);
                    }
                }
            }
            if (g_on) {
                double gs = 0.0;
                for (int j = 2; j >= 0; j--) {
                    gs += gcoef[j] * (g_f[2 * i] * cs[j] - g_f[2 * i + 1] * sn[j]);
                    bias[j] += -gs;
                }
            }
            int any_stuck = 0;
            for (int j = 0; j < 3; j++) {
                kin[j] = sei[j] ? slip_Nm : coul;
                limit[j] = sei[j] ? breakaway : coul;
                double s2 = 0.0;
                for (int k = 0; k < 3; k++) s2 += M[j][k] * qdi[k];
                base_rhs[j] = s2 + h * (tai[j] - bias[j]);
                double v = qdi[j];
                sgn[j] = v != 0.0 ? (v > 0.0 ? 1.0 : -1.0) : bdi[j];
                rhs_mov[j] = base_rhs[j] - h * kin[j] * sgn[j];
                if (sti[j]) any_stuck = 1;
            }
            constrained(A, rhs_mov, base_rhs, sti, h, x, lam);
            if (any_stuck) {
                int breaking = 0;
                for (int j = 0; j < 3; j++) {
                    if (sti[j] && fabs(lam[j]) > limit[j]) {
                        breaking = 1;
                        bdi[j] = lam[j] > 0.0 ? -1.0 : (lam[j] < 0.0 ? 1.0 : 0.0);
                        sti[j] = 0;
                    }
                }
                if (breaking) {
                    for (int j = 0; j < 3; j++) {
                        double v = qdi[j];
                        sgn[j] = v != 0.0 ? (v > 0.0 ? 1.0 : -1.0) : bdi[j];
                        rhs_mov[j] = base_rhs[j] - h * kin[j] * sgn[j];
                    }
                    constrained(A, rhs_mov, base_rhs, sti, h, x, lam);
                }
            }
            for (int j = 0; j < 3; j++) {
                double v = sti[j] ? 0.0 : x[j];
                if (!sti[j] && kin[j] > 0.0 && sgn[j] * v < 0.0) {
                    v = 0.0;
                    sti[j] = 1;
                    bdi[j] = 0.0;
                }
                qdi[j] = v;
                qi[j] = qi[j] + h * v;
            }
        }
        if (has_obj) {
            double ax = fx_tot / obj_mass;
            double ay = fy_tot / obj_mass;
            double aw = m_tot / obj_inertia;
            if (g_on) {
                ax += g_w[0];
                ay += g_w[1];
            }
            obj_vel[0] += h * ax;
            obj_vel[1] += h * ay;
            obj_vel[2] += h * aw;
            obj_pose[0] += h * obj_vel[0];
            obj_pose[1] += h * obj_vel[1];
            obj_pose[2] += h * obj_vel[2];
        }
    }
    release_all(&B);
    Py_RETURN_NONE;
}

/* ----------------------------------------------------------------------------------- link_depths */

static double pseg(double px, double py, double ax, double ay, double bx, double by) {
    double dx = bx - ax;
    double dy = by - ay;
    double den = dx * dx + dy * dy;
    double t = den == 0.0 ? 0.0 : ((px - ax) * dx + (py - ay) * dy) / den;
    if (t < 0.0)
        t = 0.0;
    else if (t > 1.0)
        t = 1.0;
    return hypot(ax + t * dx - px, ay + t * dy - py);
}

static double segseg(double ax, double ay, double bx, double by, double cx, double cy, double dx, double dy) {
    double ex = bx - ax;
    double ey = by - ay;
    double fx = dx - cx;
    double fy = dy - cy;
    double r1 = ex * (cy - ay) - ey * (cx - ax);
    double r2 = ex * (dy - ay) - ey * (dx - ax);
    double r3 = fx * (ay - cy) - fy * (ax - cx);
    double r4 = fx * (by - cy) - fy * (bx - cx);
    if (r1 * r2 < 0.0 && r3 * r4 < 0.0) return 0.0;
    return min2(min2(pseg(ax, ay, cx, cy, dx, dy), pseg(bx, by, cx, cy, dx, dy)),
                min2(pseg(cx, cy, ax, ay, bx, by), pseg(dx, dy, ax, ay, bx, by)));
}

#define N_LINK_DEPTHS_ARGS 11

static PyObject *link_depths(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != N_LINK_DEPTHS_ARGS) {
        PyErr_Format(PyExc_TypeError, "_ckernel.link_depths: takes %d arguments, got %zd", N_LINK_DEPTHS_ARGS,
                     nargs);
        return NULL;
    }
    double link_m = PyFloat_AsDouble(args[3]);
    int disc = PyObject_IsTrue(args[4]);
    double cx = PyFloat_AsDouble(args[5]);
    double cy = PyFloat_AsDouble(args[6]);
    double radius = PyFloat_AsDouble(args[7]);
    double rho = PyFloat_AsDouble(args[8]);
    if (PyErr_Occurred()) return NULL;
    Bufs B;
    B.n = 0;
    Py_buffer qv;
    if (PyObject_GetBuffer(args[0], &qv, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) != 0) {
        PyErr_SetString(PyExc_TypeError, "_ckernel: argument q must be a C-contiguous array of float64");
        return NULL;
    }
    Py_ssize_t n = qv.len / 24;
    PyBuffer_Release(&qv);
    double *q = get_buf(&B, args[0], "q", 'd', 3 * n, 0);
    double *base_pos = q ? get_buf(&B, args[1], "base_pos", 'd', 2 * n, 0) : NULL;
    double *base_R = base_pos ? get_buf(&B, args[2], "base_R", 'd', 4 * n, 0) : NULL;
    double *pts = base_R ? get_buf(&B, args[9], "pts", 'd', 8 * n, 1) : NULL;
    double *out = pts ? get_buf(&B, args[10], "out", 'd', 3 * n * (n + 1), 1) : NULL;
    if (!out) {
        release_all(&B);
        return NULL;
    }
#define PT(i, k, c) pts[8 * (i) + 2 * (k) + (c)]
#define OUT(i, k, c) out[(3 * (i) + (k)) * (n + 1) + (c)]
    for (Py_ssize_t i = 0; i < n; i++) {
        double a = 0.0, x = 0.0, y = 0.0;
        const double *R = base_R + 4 * i;
        PT(i, 0, 0) = base_pos[2 * i];
        PT(i, 0, 1) = base_pos[2 * i + 1];
        for (int k = 0; k < 3; k++) {
            a += q[3 * i + k];
            x += link_m * sin(a);
            y += link_m * cos(a);
            PT(i, k + 1, 0) = base_pos[2 * i] + R[0] * x + R[1] * y;
            PT(i, k + 1, 1) = base_pos[2 * i + 1] + R[2] * x + R[3] * y;
        }
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        double tip_c = hypot(PT(i, 3, 0) - cx, PT(i, 3, 1) - cy);
        for (int k = 0; k < 3; k++) {
            double d = -INFINITY;
            if (disc) {
                double dist = pseg(cx, cy, PT(i, k, 0), PT(i, k, 1), PT(i, k + 1, 0), PT(i, k + 1, 1));
                d = (k == 2 && tip_c <= radius + rho) ? tip_c - dist : radius + rho - dist;
            }
            OUT(i, k, 0) = d;
            const double ax = PT(i, k, 0), ay = PT(i, k, 1), bx = PT(i, k + 1, 0), by = PT(i, k + 1, 1);
            for (Py_ssize_t j = 0; j < n; j++) {
                if (j == i) {
                    OUT(i, k, 1 + j) = -INFINITY;
                    continue;
                }
                double best = -INFINITY;
                for (int m = 0; m < 3; m++) {
                    double s = segseg(ax, ay, bx, by, PT(j, m, 0), PT(j, m, 1), PT(j, m + 1, 0), PT(j, m + 1, 1));
                    if (2.0 * rho - s > best) best = 2.0 * rho - s;
                }
                OUT(i, k, 1 + j) = best;
            }
        }
    }
#undef PT
#undef OUT
    release_all(&B);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"integrate", (PyCFunction)(void (*)(void))integrate, METH_FASTCALL,
     "integrate(...): the plant's substeps in place; the arguments of hil_sim.plant._kernel.integrate."},
    {"link_depths", (PyCFunction)(void (*)(void))link_depths, METH_FASTCALL,
     "link_depths(...): every link's depths in place; the arguments of hil_sim.plant.collision.link_depths."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_ckernel",
    "The plant's integrate and link_depths kernels compiled ahead of time (C, bit for bit the numba ones).", -1,
    methods,
};

PyMODINIT_FUNC PyInit__ckernel(void) { return PyModule_Create(&module); }
