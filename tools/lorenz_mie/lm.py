"""Independent Lorenz-Mie holograms (Lee et al., Opt. Express 15, 18275 (2007); Bohren &
Huffman ch. 4): I(r) = |x + exp(ik z) E_s(r - r_p)|^2 in the focal plane, the sphere a
distance z upstream. Written from the textbook for an outside check of magservo's tracker;
shares no code or model choices with it (no objective pupil, no broadband, point sampling
on a 2x2 grid per pixel)."""
import numpy as np
from scipy.special import spherical_jn, spherical_yn

A = 2.25e-6       # radius, m
NP, NM = 1.59, 1.33
LAM = 680e-9      # vacuum wavelength, m
PX = 8e-6 / 60.0  # sample pixel, m
K = 2 * np.pi * NM / LAM
import os
UNPOLARISED = os.environ.get('UNPOL') == '1'


def mie_ab(x, m):
    nmax = int(np.round(x + 4.05 * x ** (1 / 3) + 2))
    n = np.arange(1, nmax + 1)
    mx = m * x
    jx, jxp = spherical_jn(n, x), spherical_jn(n, x, derivative=True)
    yx, yxp = spherical_yn(n, x), spherical_yn(n, x, derivative=True)
    jm, jmp = spherical_jn(n, mx), spherical_jn(n, mx, derivative=True)
    psi, psip = x * jx, jx + x * jxp
    xi, xip = x * (jx + 1j * yx), (jx + 1j * yx) + x * (jxp + 1j * yxp)
    psim, psimp = mx * jm, jm + mx * jmp
    a = (m * psim * psip - psi * psimp) / (m * psim * xip - xi * psimp)
    b = (psim * psip - m * psi * psimp) / (psim * xip - m * xi * psimp)
    return a, b


AB = mie_ab(K * A, NP / NM)


def scattered(dx, dy, dz):
    """E_s (x, y, z components) at offsets from the sphere centre (m), incident x-polarised
    unit plane wave along +z."""
    a, b = AB
    nmax = len(a)
    r = np.sqrt(dx * dx + dy * dy + dz * dz)
    ct = dz / r
    st = np.sqrt(np.maximum(0.0, 1 - ct * ct))
    rho = np.hypot(dx, dy)
    cp = np.where(rho > 0, dx / np.where(rho > 0, rho, 1), 1.0)
    sp = np.where(rho > 0, dy / np.where(rho > 0, rho, 1), 0.0)
    kr = K * r
    er = np.zeros(r.shape, complex)
    et = np.zeros(r.shape, complex)
    ep = np.zeros(r.shape, complex)
    pi_prev, pi_n = np.zeros_like(ct), np.ones_like(ct)
    for n in range(1, nmax + 1):
        if n > 1:
            pi_prev, pi_n = pi_n, ((2 * n - 1) * ct * pi_n - n * pi_prev) / (n - 1)
        tau = n * ct * pi_n - (n + 1) * pi_prev
        # Spherical Hankel h_n^(1) by upward recurrence (stable for h as a whole).
        if n == 1:
            e = np.exp(1j * kr)
            h_prev = -1j * e / kr
            h = -e * (kr + 1j) / (kr * kr)
        else:
            h_prev, h = h, (2 * n - 1) / kr * h - h_prev
        hp = h_prev - (n + 1) / kr * h
        dxi = h / kr + hp  # (rho h)'/rho
        en = 1j ** n * (2 * n + 1) / (n * (n + 1))
        an, bn = a[n - 1], b[n - 1]
        # i a_n N_e1n - b_n M_o1n
        er += en * 1j * an * cp * n * (n + 1) * st * pi_n * h / kr
        et += en * (1j * an * cp * tau * dxi - bn * cp * pi_n * h)
        ep += en * (-1j * an * sp * pi_n * dxi + bn * sp * tau * h)
    ex = er * st * cp + et * ct * cp - ep * sp
    ey = er * st * sp + et * ct * sp + ep * cp
    ez = er * ct - et * st
    return ex, ey, ez


def image(xp, yp, z, w=128, h=128, sub=2):
    """Mean relative intensity per pixel (background 1) of a sphere centred over pixel
    coordinates (xp, yp) (centre of pixel (0,0) at (0,0)), z m upstream of the focal plane."""
    o = (np.arange(sub) + 0.5) / sub - 0.5
    acc = np.zeros((h, w))
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    for sy in o:
        for sx in o:
            dx = (cols + sx - xp) * PX
            dy = (rows + sy - yp) * PX
            dz = np.full_like(dx, z)
            ph = np.exp(-1j * K * z)  # the incident phase at the sphere, z upstream
            ex, ey, ez = scattered(dx, dy, dz)
            i_x = np.abs(1 + ph * ex) ** 2 + np.abs(ph * ey) ** 2 + np.abs(ph * ez) ** 2
            if UNPOLARISED:
                # y-polarised light: the x-polarised pattern turned by 90 degrees.
                ex, ey, ez = scattered(dy, dx, dz)
                i_x = 0.5 * (i_x + np.abs(1 + ph * ex) ** 2 + np.abs(ph * ey) ** 2 + np.abs(ph * ez) ** 2)
            acc += i_x
    return acc / (sub * sub)
