"""Float64 NumPy reference of LWPR, written directly from docs/lwpr-algorithm.md.

A deliberately plain implementation: a Python list of RF objects per output,
a Python list of projections per RF, loops everywhere, full N x N metric
matrices (with diag_only only their diagonals are read or written). It shares
no code with jlearn.learners.lwpr; tests feed both the same streams.
"""

from __future__ import annotations

import numpy as np


class Proj:
    """One PLS projection of an RF (doc, "State of one RF", per projection r)."""

    def __init__(self, n, k, init_S2, init_lambda, n_data):
        e = np.zeros(n)
        e[k] = 1.0
        self.U = e.copy()
        self.P = e.copy()
        self.SXresYres = np.zeros(n)
        self.SSXres = np.zeros(n)
        self.SSs2 = init_S2
        self.SSYres = 0.0
        self.beta = 0.0
        self.H = 0.0
        self.r = 0.0
        self.sum_w = 1e-10
        self.sum_e_cv2 = 0.0
        self.n_data = n_data
        self.lam = init_lambda
        self.s = 0.0


class RF:
    def __init__(self, m, c, D, M, alpha, beta0, nreg):
        n = m.n
        self.c = c.copy()
        self.D = D.copy()
        self.M = M.copy()
        self.alpha = alpha.copy()
        self.b = np.log(alpha + 1e-10)
        self.h = np.zeros((n, n))
        self.x0 = np.zeros(n)
        self.var_x = np.zeros(n)
        self.beta0 = float(beta0)
        self.sum_e2 = 0.0
        self.SSp = 0.0
        self.trust = False
        self.proj = [Proj(n, k, m.init_S2, m.init_lambda, 1e-10) for k in range(nreg)]


def _kernel(kind, q):
    if kind == "gaussian":
        return np.exp(-0.5 * q)
    a = 1.0 - q / 4.0
    return a * a if a > 0.0 else 0.0


def _dw(kind, w):
    """(dw/dq, d2w/dq2) at activation w."""
    if kind == "gaussian":
        return -0.5 * w, 0.25 * w
    return -0.5 * np.sqrt(w), 0.125


class RefLWPR:
    """Reference model. Parameters as in the doc's table."""

    def __init__(self, n_in, n_out=1, norm_in=1.0, norm_out=1.0, init_D=25.0,
                 init_alpha=50.0, diag_only=True, update_D=True, meta=False,
                 meta_rate=250.0, penalty=1e-6, w_gen=0.1, w_prune=1.0,
                 init_lambda=0.999, final_lambda=0.99999, tau_lambda=0.9999,
                 init_S2=1e-10, add_threshold=0.5, kernel="gaussian", max_proj=None,
                 max_rfs=None, prune_rule="wider"):
        n = self.n = n_in
        self.n_out = n_out
        self.norm_in = np.ones(n) * np.asarray(norm_in, float)
        self.norm_out = np.ones(n_out) * np.asarray(norm_out, float)
        D = np.asarray(init_D, float)
        self.init_D = D * np.eye(n) if D.ndim == 0 else (np.diag(D) if D.ndim == 1 else D.copy())
        self.init_M = np.linalg.cholesky(self.init_D).T
        A = np.asarray(init_alpha, float)
        if A.ndim == 0:
            A = np.full((n, n), float(A))
        elif A.ndim == 1:
            A2 = np.full((n, n), A.mean())
            np.fill_diagonal(A2, A)
            A = A2
        self.init_alpha = A
        self.diag_only, self.update_D, self.meta = diag_only, update_D, meta
        self.meta_rate, self.penalty = meta_rate, penalty
        self.w_gen, self.w_prune = w_gen, w_prune
        self.init_lambda, self.final_lambda, self.tau_lambda = init_lambda, final_lambda, tau_lambda
        self.init_S2, self.add_threshold, self.kernel = init_S2, add_threshold, kernel
        self.max_proj = n if max_proj is None else max_proj
        self.max_rfs = max_rfs  # None: unbounded lists
        self.prune_rule = prune_rule
        self.subs = [[] for _ in range(n_out)]
        self.n_overflow = [0] * n_out
        self.n_proj_overflow = [0] * n_out
        self.n_pruned = [0] * n_out

    # -- helpers -----------------------------------------------------------
    def entries(self):
        """The metric entries (n, m) that are parameters."""
        n = self.n
        if self.diag_only:
            return [(i, i) for i in range(n)]
        return [(i, j) for i in range(n) for j in range(i, n)]

    def q_of(self, rf, xn):
        d = xn - rf.c
        if self.diag_only:
            return float(sum(rf.D[i, i] * d[i] * d[i] for i in range(self.n)))
        return float(d @ rf.D @ d)

    @staticmethod
    def project(rf, z):
        s = []
        xres = []
        zr = z.copy()
        for p in rf.proj:
            xres.append(zr.copy())
            sr = float(p.U @ zr)
            s.append(sr)
            zr = zr - p.P * sr
        return s, xres

    def n_eff(self, rf):
        R = len(rf.proj)
        return R if rf.proj[R - 1].n_data > 2 * self.n else R - 1

    # -- update --------------------------------------------------------------
    def update(self, x, y):
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            return np.zeros(self.n_out)
        xn = x / self.norm_in
        yn = y / self.norm_out
        out = np.zeros(self.n_out)
        for o in range(self.n_out):
            out[o] = self._update_sub(o, xn, yn[o]) * self.norm_out[o]
        return out

    def _update_sub(self, o, xn, yn):
        rfs = self.subs[o]
        n = self.n
        self._cur_out = o
        ws = [_kernel(self.kernel, self.q_of(rf, xn)) for rf in rfs]
        # Largest and second largest activation.
        i_max = i_sec = -1
        w_max = w_sec = 0.0
        for i, w in enumerate(ws):
            if i_max < 0 or w > w_max:
                i_sec, w_sec = i_max, w_max
                i_max, w_max = i, w
            elif i_sec < 0 or w > w_sec:
                i_sec, w_sec = i, w
        num = den = 0.0
        for rf, w in zip(rfs, ws):
            if w > 0.001:
                yp = self._update_rf(rf, xn, yn, w)
                if rf.trust:
                    num += w * yp
                    den += w
        if w_max <= self.w_gen:
            if self.max_rfs is not None and len(rfs) >= self.max_rfs:
                self.n_overflow[o] += 1
            else:
                tmpl = rfs[i_max] if i_max >= 0 else None
                if tmpl is not None and w_max > 0.1 * self.w_gen and tmpl.trust:
                    new = RF(self, xn, tmpl.D, tmpl.M, tmpl.alpha, tmpl.beta0, len(tmpl.proj))
                else:
                    new = RF(self, xn, self.init_D, self.init_M, self.init_alpha, yn,
                             2 if n > 1 else 1)
                rfs.append(new)
        elif i_sec >= 0 and w_sec > self.w_prune:
            a, b = rfs[i_max], rfs[i_sec]
            ta, tb = np.trace(a.D), np.trace(b.D)
            if self.diag_only:
                ta = sum(a.D[i, i] for i in range(n))
                tb = sum(b.D[i, i] for i in range(n))
            if self.prune_rule == "narrower":  # the larger trace(D) goes
                victim = i_max if ta > tb else i_sec
            else:  # the smaller trace(D) goes
                victim = i_max if ta < tb else i_sec
            rfs.pop(victim)
            self.n_pruned[o] += 1
        return num / den if den > 0 else 0.0

    def _update_rf(self, rf, xn, yn, w):
        n = self.n
        pr = rf.proj
        R = len(pr)
        # a. means
        S = pr[0].lam * pr[0].sum_w
        rf.x0 = (S * rf.x0 + w * xn) / (S + w)
        rf.var_x = (S * rf.var_x + w * (xn - rf.x0) ** 2) / (S + w)
        rf.beta0 = (S * rf.beta0 + w * yn) / (S + w)
        z = xn - rf.x0
        t = yn - rf.beta0
        # b. PLS with the old projections
        s, xres = self.project(rf, z)
        e_cv = []
        acc = 0.0
        for r in range(R):
            acc += pr[r].beta * s[r]
            e_cv.append(t - acc)
        for p in pr:
            p.sum_w = p.lam * p.sum_w + w
        for r, p in enumerate(pr):
            ytar = t if r == 0 else e_cv[r - 1]
            p.SXresYres = (0.9 + 0.1 * p.lam) * p.SXresYres + w * ytar * xres[r]
            nn = float(p.SXresYres @ p.SXresYres)
            if nn > 1e-24:
                p.U = p.SXresYres / np.sqrt(nn)
            p.SSs2 = p.lam * p.SSs2 + w * s[r] ** 2
            p.SSYres = p.lam * p.SSYres + w * ytar * s[r]
            p.SSXres = p.lam * p.SSXres + w * s[r] * xres[r]
            p.beta = p.SSYres / p.SSs2
            p.P = p.SSXres / p.SSs2
        rf.SSp = pr[R - 1].lam * rf.SSp + sum(w * w * s[r] ** 2 / pr[r].SSs2 for r in range(R))
        s, _ = self.project(rf, z)
        for r in range(R):
            pr[r].s = s[r]
        Re = self.n_eff(rf)
        yhat = sum(pr[r].beta * s[r] for r in range(Re))
        e = t - yhat
        ecs = e_cv[Re - 1] if Re > 0 else t
        if pr[0].n_data * (1.0 - pr[0].lam) > 0.1:
            rf.sum_e2 = pr[R - 1].lam * rf.sum_e2 + w * e * e
            for r in range(R):
                pr[r].sum_e_cv2 = pr[r].lam * pr[r].sum_e_cv2 + w * e_cv[r] ** 2
        if pr[0].n_data > 2 * n:
            rf.trust = True
        yout = yhat + rf.beta0
        # d. distance metric
        if self.update_D:
            self._update_metric(rf, xn, w, s, e, ecs)
        # e. projection adding
        if R < n:
            mse = [p.sum_e_cv2 / p.sum_w + 1e-10 for p in pr]
            if (R >= 2 and mse[R - 1] < self.add_threshold * mse[R - 2]
                    and pr[R - 1].n_data > 0.99 * pr[0].n_data
                    and pr[R - 1].n_data * (1.0 - pr[R - 1].lam) > 0.5):
                if R < self.max_proj:
                    pr.append(Proj(n, R, self.init_S2, self.init_lambda, 0.0))
                    rf.SSp = 0.0
                else:
                    self.n_proj_overflow[self._cur_out] += 1
        # f. counts and forgetting
        for p in pr:
            p.n_data = p.lam * p.n_data + 1.0
            p.lam = self.tau_lambda * p.lam + self.final_lambda * (1.0 - self.tau_lambda)
        return yout

    _cur_out = 0

    def _update_metric(self, rf, xn, w, s, e, ecs):
        n = self.n
        pr = rf.proj
        R = len(pr)
        g = self.penalty / n
        ok = [p.n_data * (1.0 - pr[0].lam) > 0.1 for p in pr]
        if not ok[0]:
            return
        h = w * sum(s[r] ** 2 / pr[r].SSs2 for r in range(R) if ok[r])
        W = pr[0].sum_w
        if R > 1 and pr[R - 1].n_data <= 2 * n:
            E = pr[R - 2].sum_e_cv2
        else:
            E = pr[R - 1].sum_e_cv2
        T = min(1.0, (rf.sum_e2 / (E + 1e-10)) ** 4)
        Ps = [s[r] / pr[r].SSs2 if ok[r] else 0.0 for r in range(R)]
        Pse = [e * Ps[r] for r in range(R)]
        dJ1dw = -E / W + ecs ** 2
        for r in range(R):
            dJ1dw -= 2.0 * Pse[r] * pr[r].H + 2.0 * Ps[r] ** 2 * pr[r].r
        dJ1dw /= W
        dwdq, d2wdq2 = _dw(self.kernel, w)
        dx = xn - rf.c
        M, D = rf.M, rf.D
        if self.meta:
            sPse = sum(s[j] * Pse[j] for j in range(R))
            d2J1dw2 = 2.0 * (e * e * h / w - ecs ** 2 / W) + E / W ** 2
            for r in range(R):
                d2J1dw2 += 4.0 * (Pse[r] / W + Ps[r] * sPse) * pr[r].H
            d2J1dw2 /= W
        entries = self.entries()
        dJdM = {}
        for (a, m) in entries:
            if self.diag_only:
                dq = 2.0 * M[a, a] * dx[a] ** 2
                dJ2 = 4.0 * g * D[a, a] * M[a, a]
            else:
                dq = 2.0 * float(M[a, :] @ dx) * dx[m]
                dJ2 = 4.0 * g * float(M[a, :] @ D[:, m])
            dwdM = dwdq * dq
            dJ = (w / W) * dJ2 + dwdM * dJ1dw
            if self.meta:
                d2w = d2wdq2 * dq ** 2 + 2.0 * dwdq * dx[m] ** 2
                if self.diag_only:
                    d2J2 = 4.0 * g * (D[a, a] + 2.0 * M[a, a] ** 2)
                else:
                    d2J2 = 4.0 * g * (D[m, m] + float(np.sum(M[a, a:] ** 2))
                                      + M[a, m] ** 2)
                d2J = (w / W) * d2J2 + d2w * dJ1dw + dwdM ** 2 * d2J1dw2
                aux = min(0.1, max(-0.1, self.meta_rate * T * dJ * rf.h[a, m]))
                rf.b[a, m] = min(10.0, max(-10.0, rf.b[a, m] - aux))
                rf.alpha[a, m] = np.exp(rf.b[a, m])
                rf.h[a, m] = (rf.h[a, m] * max(0.0, 1.0 - rf.alpha[a, m] * d2J * T)
                              - rf.alpha[a, m] * T * dJ)
            dJdM[(a, m)] = dJ
        maxM = max(abs(M[a, m]) for (a, m) in entries)
        for (a, m) in entries:
            dM = rf.alpha[a, m] * T * dJdM[(a, m)]
            if dM > 0.1 * maxM:
                rf.alpha[a, m] *= 0.5
            else:
                M[a, m] -= dM
        if self.diag_only:
            for i in range(n):
                D[i, i] = M[i, i] ** 2
        else:
            rf.D = M.T @ M
        for r in range(R):
            if ok[r]:
                p = pr[r]
                p.H = p.lam * p.H + (w / (1.0 - h)) * s[r] * ecs * T
                p.r = p.lam * p.r + (w * w * ecs ** 2 / (1.0 - h)) * s[r] ** 2 * T

    # -- prediction ------------------------------------------------------------
    def _locals(self, o, xn, cutoff):
        out = []
        for rf in self.subs[o]:
            w = _kernel(self.kernel, self.q_of(rf, xn))
            if rf.trust and w > cutoff:
                s, _ = self.project(rf, xn - rf.x0)
                Re = self.n_eff(rf)
                yl = rf.beta0 + sum(rf.proj[r].beta * s[r] for r in range(Re))
                out.append((rf, w, s, Re, yl))
        return out

    def predict(self, x, cutoff=0.001):
        xn = np.asarray(x, float) / self.norm_in
        ys = np.zeros(self.n_out)
        cs = np.zeros(self.n_out)
        for o in range(self.n_out):
            loc = self._locals(o, xn, cutoff)
            sw = sum(l[1] for l in loc)
            if sw <= 0:
                ys[o], cs[o] = 0.0, 1e20
                continue
            swy = sum(w * yl for (_, w, _, _, yl) in loc)
            y = swy / sw
            v = 0.0
            for (rf, w, s, Re, yl) in loc:
                p = rf.proj[Re - 1]
                lev = sum(s[r] ** 2 / rf.proj[r].SSs2 for r in range(Re))
                sig2 = p.sum_e_cv2 / (p.sum_w - rf.SSp) * (1.0 + w * lev)
                v += w * sig2 + w * yl * yl
            v -= swy * y
            ys[o] = y * self.norm_out[o]
            cs[o] = np.sqrt(abs(v)) / sw * self.norm_out[o]
        return ys, cs

    def jacobian(self, x, cutoff=0.001):
        xn = np.asarray(x, float) / self.norm_in
        n = self.n
        J = np.zeros((self.n_out, n))
        ys = np.zeros(self.n_out)
        for o in range(self.n_out):
            loc = self._locals(o, xn, cutoff)
            sw = sum(l[1] for l in loc)
            if sw <= 0:
                continue
            y = sum(w * yl for (_, w, _, _, yl) in loc) / sw
            acc = np.zeros(n)
            sdw = np.zeros(n)
            for (rf, w, s, Re, yl) in loc:
                dwdq, _ = _dw(self.kernel, w)
                Dd = rf.D @ (xn - rf.c)
                if self.diag_only:
                    Dd = np.diag(rf.D) * (xn - rf.c)
                dwdx = 2.0 * dwdq * Dd
                G = np.eye(n)
                slope = np.zeros(n)
                for r in range(Re):
                    p = rf.proj[r]
                    slope += p.beta * (G @ p.U)
                    G = G @ (np.eye(n) - np.outer(p.U, p.P))
                acc += yl * dwdx + w * slope
                sdw += dwdx
            ys[o] = y * self.norm_out[o]
            J[o] = (acc - y * sdw) / sw * self.norm_out[o] / self.norm_in
        return ys, J

    def num_rfs(self):
        return np.array([len(r) for r in self.subs])
