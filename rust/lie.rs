//! SO(3), SE(3) and Sim(3): exp, log, compose, inverse, action, adjoint and Jacobians.
//!
//! Conventions (docs/conventions.md, shared with `mambavo.geometry`):
//! storage `[qx qy qz qw]`, `[tx ty tz qx qy qz qw]`, `[tx ty tz qx qy qz qw s]`;
//! tangents translation first: se(3) `[ρ, φ]`, sim(3) `[ρ, φ, σ]`;
//! `Jl(x)`: `exp(x + δ) ≈ exp(Jl δ) exp(x)`, `Jr(x) = Jl(−x)`.

use nalgebra::{Matrix3, Matrix6, Quaternion, SMatrix, SVector, Vector3, Vector6};

pub type Vector7 = SVector<f64, 7>;
pub type Matrix7 = SMatrix<f64, 7, 7>;

/// Below this angle coefficients that only divide (no cancellation) use their Taylor series,
/// to avoid 0/0; four terms are exact to double precision here.
const SMALL_ANGLE: f64 = 1e-2;

/// Skew-symmetric matrix `[v]×`, so that `[v]× w = v × w`.
pub fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Below this angle the coefficients with a cancelling closed form are summed as series
/// (`SERIES_TERMS` terms are exact to double precision here); above it the closed forms
/// lose less than 1e-12 relative.
const SERIES_ANGLE: f64 = 0.3;
const SERIES_TERMS: usize = 9;

/// `Σ_m (−1)^m c(m) θ^{2m}` for the first `SERIES_TERMS` terms.
fn alternating_series(theta: f64, c: impl Fn(u32) -> f64) -> f64 {
    let t2 = theta * theta;
    let (mut sum, mut pow) = (0.0, 1.0);
    for m in 0..SERIES_TERMS as u32 {
        let sign = if m % 2 == 0 { 1.0 } else { -1.0 };
        sum += sign * c(m) * pow;
        pow *= t2;
    }
    sum
}

fn factorial(n: u32) -> f64 {
    (1..=n).map(f64::from).product()
}

/// `(1 − cos θ)/θ²`, written as `2 sin²(θ/2)/θ²`, which does not cancel.
fn coef_a(theta: f64) -> f64 {
    if theta < SMALL_ANGLE {
        alternating_series(theta, |m| 1.0 / factorial(2 * m + 2))
    } else {
        let h = (0.5 * theta).sin();
        2.0 * h * h / (theta * theta)
    }
}

/// `(θ − sin θ)/θ³`.
fn coef_b(theta: f64) -> f64 {
    if theta < SERIES_ANGLE {
        alternating_series(theta, |m| 1.0 / factorial(2 * m + 3))
    } else {
        (theta - theta.sin()) / (theta * theta * theta)
    }
}

/// `(1 − (θ/2) cot(θ/2))/θ²`: the `[φ]×²` coefficient of `Jl⁻¹` (Bernoulli series).
fn coef_d(theta: f64) -> f64 {
    if theta < SMALL_ANGLE {
        let t2 = theta * theta;
        1.0 / 12.0 + t2 * (1.0 / 720.0 + t2 * (1.0 / 30240.0 + t2 * (1.0 / 1209600.0)))
    } else {
        let h = 0.5 * theta;
        (1.0 - h * h.cos() / h.sin()) / (theta * theta)
    }
}

/// `(θ² + 2 cos θ − 2)/(2θ⁴)`, Barfoot's second Q coefficient.
fn coef_q2(theta: f64) -> f64 {
    if theta < SERIES_ANGLE {
        alternating_series(theta, |m| 1.0 / factorial(2 * m + 4))
    } else {
        let t2 = theta * theta;
        (t2 + 2.0 * theta.cos() - 2.0) / (2.0 * t2 * t2)
    }
}

/// `(2θ − 3 sin θ + θ cos θ)/(2θ⁵)`, Barfoot's third Q coefficient.
fn coef_q3(theta: f64) -> f64 {
    if theta < SERIES_ANGLE {
        alternating_series(theta, |m| f64::from(m + 1) / factorial(2 * m + 5))
    } else {
        let t2 = theta * theta;
        (2.0 * theta - 3.0 * theta.sin() + theta * theta.cos()) / (2.0 * t2 * t2 * theta)
    }
}

/// Rotation as a unit quaternion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SO3 {
    pub q: Quaternion<f64>,
}

impl SO3 {
    pub fn identity() -> Self {
        SO3 { q: Quaternion::new(1.0, 0.0, 0.0, 0.0) }
    }

    /// From `[qx qy qz qw]`, normalised.
    pub fn from_xyzw(x: f64, y: f64, z: f64, w: f64) -> Self {
        let n = (x * x + y * y + z * z + w * w).sqrt();
        SO3 { q: Quaternion::new(w / n, x / n, y / n, z / n) }
    }

    pub fn to_xyzw(&self) -> [f64; 4] {
        [self.q.i, self.q.j, self.q.k, self.q.w]
    }

    /// Rodrigues' formula as a quaternion `[sin(θ/2) φ/θ, cos(θ/2)]`.
    pub fn exp(phi: &Vector3<f64>) -> Self {
        let theta = phi.norm();
        let half = 0.5 * theta;
        let k = if theta < SMALL_ANGLE {
            let t2 = theta * theta;
            0.5 - t2 / 48.0 + t2 * t2 / 3840.0 - t2 * t2 * t2 / 645120.0
        } else {
            half.sin() / theta
        };
        SO3 { q: Quaternion::new(half.cos(), k * phi.x, k * phi.y, k * phi.z) }
    }

    /// Inverse of `exp` on θ ∈ [0, π]; q and −q give the same vector.
    pub fn log(&self) -> Vector3<f64> {
        let (mut w, mut v) = (self.q.w, self.q.imag());
        if w < 0.0 {
            w = -w;
            v = -v;
        }
        let n = v.norm();
        // θ/n = 2 atan2(n, w)/n, with its series when n → 0 (w → 1).
        let k = if n < 1e-3 {
            let x = n * n / (w * w);
            2.0 / w * (1.0 - x / 3.0 + x * x / 5.0 - x * x * x / 7.0)
        } else {
            2.0 * n.atan2(w) / n
        };
        v * k
    }

    pub fn compose(&self, other: &SO3) -> SO3 {
        SO3 { q: self.q * other.q }
    }

    pub fn inverse(&self) -> SO3 {
        SO3 { q: self.q.conjugate() }
    }

    pub fn act(&self, p: &Vector3<f64>) -> Vector3<f64> {
        let u = self.q.imag();
        let c = u.cross(p);
        p + 2.0 * (self.q.w * c + u.cross(&c))
    }

    pub fn matrix(&self) -> Matrix3<f64> {
        let (x, y, z, w) = (self.q.i, self.q.j, self.q.k, self.q.w);
        Matrix3::new(
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        )
    }

    /// Shepperd's method: branch on the largest of trace and diagonal for stability.
    pub fn from_matrix(r: &Matrix3<f64>) -> SO3 {
        let tr = r.trace();
        let (w, x, y, z);
        if tr > r[(0, 0)] && tr > r[(1, 1)] && tr > r[(2, 2)] {
            let s = 2.0 * (1.0 + tr).sqrt();
            w = 0.25 * s;
            x = (r[(2, 1)] - r[(1, 2)]) / s;
            y = (r[(0, 2)] - r[(2, 0)]) / s;
            z = (r[(1, 0)] - r[(0, 1)]) / s;
        } else if r[(0, 0)] >= r[(1, 1)] && r[(0, 0)] >= r[(2, 2)] {
            let s = 2.0 * (1.0 + r[(0, 0)] - r[(1, 1)] - r[(2, 2)]).sqrt();
            w = (r[(2, 1)] - r[(1, 2)]) / s;
            x = 0.25 * s;
            y = (r[(0, 1)] + r[(1, 0)]) / s;
            z = (r[(0, 2)] + r[(2, 0)]) / s;
        } else if r[(1, 1)] >= r[(2, 2)] {
            let s = 2.0 * (1.0 + r[(1, 1)] - r[(0, 0)] - r[(2, 2)]).sqrt();
            w = (r[(0, 2)] - r[(2, 0)]) / s;
            x = (r[(0, 1)] + r[(1, 0)]) / s;
            y = 0.25 * s;
            z = (r[(1, 2)] + r[(2, 1)]) / s;
        } else {
            let s = 2.0 * (1.0 + r[(2, 2)] - r[(0, 0)] - r[(1, 1)]).sqrt();
            w = (r[(1, 0)] - r[(0, 1)]) / s;
            x = (r[(0, 2)] + r[(2, 0)]) / s;
            y = (r[(1, 2)] + r[(2, 1)]) / s;
            z = 0.25 * s;
        }
        SO3::from_xyzw(x, y, z, w)
    }

    pub fn adjoint(&self) -> Matrix3<f64> {
        self.matrix()
    }
}

/// SO(3) left Jacobian `Jl(φ) = I + A[φ]× + B[φ]×²`.
pub fn so3_left_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta = phi.norm();
    let w = hat(phi);
    Matrix3::identity() + coef_a(theta) * w + coef_b(theta) * w * w
}

pub fn so3_right_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    so3_left_jacobian(&-phi)
}

/// `Jl⁻¹(φ) = I − ½[φ]× + D[φ]×²` (singular only at θ = 2π).
pub fn so3_left_jacobian_inv(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta = phi.norm();
    let w = hat(phi);
    Matrix3::identity() - 0.5 * w + coef_d(theta) * w * w
}

pub fn so3_right_jacobian_inv(phi: &Vector3<f64>) -> Matrix3<f64> {
    so3_left_jacobian_inv(&-phi)
}

/// Rigid transform `T·p = R p + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SE3 {
    pub rot: SO3,
    pub t: Vector3<f64>,
}

impl SE3 {
    pub fn identity() -> Self {
        SE3 { rot: SO3::identity(), t: Vector3::zeros() }
    }

    /// From `[tx ty tz qx qy qz qw]` (quaternion normalised).
    pub fn from_slice(v: &[f64]) -> Self {
        SE3 { rot: SO3::from_xyzw(v[3], v[4], v[5], v[6]), t: Vector3::new(v[0], v[1], v[2]) }
    }

    pub fn write(&self, out: &mut [f64]) {
        out[..3].copy_from_slice(self.t.as_slice());
        out[3..7].copy_from_slice(&self.rot.to_xyzw());
    }

    pub fn exp(xi: &Vector6<f64>) -> Self {
        let rho = xi.fixed_rows::<3>(0).into_owned();
        let phi = xi.fixed_rows::<3>(3).into_owned();
        SE3 { rot: SO3::exp(&phi), t: so3_left_jacobian(&phi) * rho }
    }

    pub fn log(&self) -> Vector6<f64> {
        let phi = self.rot.log();
        let rho = so3_left_jacobian_inv(&phi) * self.t;
        Vector6::new(rho.x, rho.y, rho.z, phi.x, phi.y, phi.z)
    }

    pub fn compose(&self, other: &SE3) -> SE3 {
        SE3 { rot: self.rot.compose(&other.rot), t: self.rot.act(&other.t) + self.t }
    }

    pub fn inverse(&self) -> SE3 {
        let rinv = self.rot.inverse();
        SE3 { rot: rinv, t: -rinv.act(&self.t) }
    }

    pub fn act(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rot.act(p) + self.t
    }

    /// `[[R, [t]× R], [0, R]]`.
    pub fn adjoint(&self) -> Matrix6<f64> {
        let r = self.rot.matrix();
        let mut ad = Matrix6::zeros();
        ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        ad.fixed_view_mut::<3, 3>(0, 3).copy_from(&(hat(&self.t) * r));
        ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
        ad
    }

    pub fn matrix(&self) -> nalgebra::Matrix4<f64> {
        let mut m = nalgebra::Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.rot.matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.t);
        m
    }
}

/// Barfoot's `Q(ρ, φ)`: the off-diagonal block of the SE(3) left Jacobian.
fn se3_q(rho: &Vector3<f64>, phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta = phi.norm();
    let p = hat(phi);
    let r = hat(rho);
    let pr = p * r;
    let rp = r * p;
    let prp = pr * p;
    0.5 * r
        + coef_b(theta) * (pr + rp + prp)
        + coef_q2(theta) * (p * pr + rp * p - 3.0 * prp)
        + coef_q3(theta) * (prp * p + p * prp)
}

/// SE(3) left Jacobian `[[Jl(φ), Q(ρ, φ)], [0, Jl(φ)]]`.
pub fn se3_left_jacobian(xi: &Vector6<f64>) -> Matrix6<f64> {
    let rho = xi.fixed_rows::<3>(0).into_owned();
    let phi = xi.fixed_rows::<3>(3).into_owned();
    let jl = so3_left_jacobian(&phi);
    let mut j = Matrix6::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&jl);
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&se3_q(&rho, &phi));
    j.fixed_view_mut::<3, 3>(3, 3).copy_from(&jl);
    j
}

pub fn se3_right_jacobian(xi: &Vector6<f64>) -> Matrix6<f64> {
    se3_left_jacobian(&-xi)
}

/// `[[Jl⁻¹, −Jl⁻¹ Q Jl⁻¹], [0, Jl⁻¹]]`.
pub fn se3_left_jacobian_inv(xi: &Vector6<f64>) -> Matrix6<f64> {
    let rho = xi.fixed_rows::<3>(0).into_owned();
    let phi = xi.fixed_rows::<3>(3).into_owned();
    let jinv = so3_left_jacobian_inv(&phi);
    let mut j = Matrix6::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&jinv);
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-jinv * se3_q(&rho, &phi) * jinv));
    j.fixed_view_mut::<3, 3>(3, 3).copy_from(&jinv);
    j
}

pub fn se3_right_jacobian_inv(xi: &Vector6<f64>) -> Matrix6<f64> {
    se3_left_jacobian_inv(&-xi)
}

/// `I_n(σ) = ∫₀¹ uⁿ e^{σu} du` for n = 0..=N−1, accurate for every σ.
fn exp_moments<const N: usize>(sigma: f64) -> [f64; N] {
    let mut out = [0.0; N];
    if sigma.abs() <= 2.0 {
        // Σ_k σ^k / (k! (n + k + 1)); 40 terms reach 2^40/40! ≈ 1e-36.
        for (n, o) in out.iter_mut().enumerate() {
            let mut term = 1.0;
            let mut sum = 0.0;
            for k in 0..40 {
                if k > 0 {
                    term *= sigma / k as f64;
                }
                sum += term / (n + k + 1) as f64;
            }
            *o = sum;
        }
    } else {
        // Backward recurrence I_{n−1} = (e^σ − σ I_n)/n: each step shrinks the error by
        // |σ|/n < 1, so a crude start value far above the needed order is enough.
        let e = sigma.exp();
        let start = N + 40 + (2.0 * sigma.abs()).ceil() as usize;
        let mut value = e / (start as f64 + 1.0 + sigma);
        for n in (1..=start).rev() {
            value = (e - sigma * value) / n as f64;
            if n - 1 < N {
                out[n - 1] = value;
            }
        }
    }
    out
}

/// Coefficients of `W(σ, φ) = C I + A[φ]× + B[φ]×² = ∫₀¹ e^{σu} exp(u[φ]×) du`.
fn sim3_w_coefficients(sigma: f64, theta: f64) -> (f64, f64, f64) {
    const SERIES_ANGLE: f64 = 0.5;
    const TERMS: usize = 11;
    if theta < SERIES_ANGLE {
        // sin(uθ)/θ and (1 − cos(uθ))/θ² expanded in θ, integrated against e^{σu}.
        let moments = exp_moments::<{ 2 * TERMS + 3 }>(sigma);
        let t2 = theta * theta;
        let (mut a, mut b) = (0.0, 0.0);
        let mut pow = 1.0;
        let mut fact_odd = 1.0; // (2m+1)!
        let mut fact_even = 2.0; // (2m+2)!
        for m in 0..TERMS {
            let sign = if m % 2 == 0 { 1.0 } else { -1.0 };
            a += sign * pow / fact_odd * moments[2 * m + 1];
            b += sign * pow / fact_even * moments[2 * m + 2];
            pow *= t2;
            fact_odd *= ((2 * m + 2) * (2 * m + 3)) as f64;
            fact_even *= ((2 * m + 3) * (2 * m + 4)) as f64;
        }
        (moments[0], a, b)
    } else {
        let s = sigma.exp();
        let c = if sigma == 0.0 { 1.0 } else { sigma.exp_m1() / sigma };
        let (sn, cs) = theta.sin_cos();
        let (a_, b_) = (s * sn, s * cs);
        let den = theta * theta + sigma * sigma;
        let a = (a_ * sigma + (1.0 - b_) * theta) / (theta * den);
        let b = (c - ((b_ - 1.0) * sigma + a_ * theta) / den) / (theta * theta);
        (c, a, b)
    }
}

/// `W(σ, φ)`, which maps ρ to the translation of `exp_Sim3([ρ, φ, σ])`.
pub fn sim3_w(sigma: f64, phi: &Vector3<f64>) -> Matrix3<f64> {
    let (c, a, b) = sim3_w_coefficients(sigma, phi.norm());
    let w = hat(phi);
    c * Matrix3::identity() + a * w + b * w * w
}

/// Similarity `S·p = s R p + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sim3 {
    pub rot: SO3,
    pub t: Vector3<f64>,
    pub s: f64,
}

impl Sim3 {
    pub fn identity() -> Self {
        Sim3 { rot: SO3::identity(), t: Vector3::zeros(), s: 1.0 }
    }

    /// From `[tx ty tz qx qy qz qw s]`.
    pub fn from_slice(v: &[f64]) -> Self {
        Sim3 {
            rot: SO3::from_xyzw(v[3], v[4], v[5], v[6]),
            t: Vector3::new(v[0], v[1], v[2]),
            s: v[7],
        }
    }

    pub fn write(&self, out: &mut [f64]) {
        out[..3].copy_from_slice(self.t.as_slice());
        out[3..7].copy_from_slice(&self.rot.to_xyzw());
        out[7] = self.s;
    }

    pub fn exp(zeta: &Vector7) -> Self {
        let rho = zeta.fixed_rows::<3>(0).into_owned();
        let phi = zeta.fixed_rows::<3>(3).into_owned();
        let sigma = zeta[6];
        Sim3 { rot: SO3::exp(&phi), t: sim3_w(sigma, &phi) * rho, s: sigma.exp() }
    }

    pub fn log(&self) -> Vector7 {
        let phi = self.rot.log();
        let sigma = self.s.ln();
        let w = sim3_w(sigma, &phi);
        // W is invertible for θ ≤ π (its eigenvalues are ∫e^{σu}e^{±iuθ}du ≠ 0).
        let rho = w.lu().solve(&self.t).unwrap_or_else(Vector3::zeros);
        let mut z = Vector7::zeros();
        z.fixed_rows_mut::<3>(0).copy_from(&rho);
        z.fixed_rows_mut::<3>(3).copy_from(&phi);
        z[6] = sigma;
        z
    }

    pub fn compose(&self, other: &Sim3) -> Sim3 {
        Sim3 {
            rot: self.rot.compose(&other.rot),
            t: self.s * self.rot.act(&other.t) + self.t,
            s: self.s * other.s,
        }
    }

    pub fn inverse(&self) -> Sim3 {
        let rinv = self.rot.inverse();
        let sinv = 1.0 / self.s;
        Sim3 { rot: rinv, t: -sinv * rinv.act(&self.t), s: sinv }
    }

    pub fn act(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.s * self.rot.act(p) + self.t
    }

    /// `[[sR, [t]× R, −t], [0, R, 0], [0, 0, 1]]`.
    pub fn adjoint(&self) -> Matrix7 {
        let r = self.rot.matrix();
        let mut ad = Matrix7::zeros();
        ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&(self.s * r));
        ad.fixed_view_mut::<3, 3>(0, 3).copy_from(&(hat(&self.t) * r));
        ad.fixed_view_mut::<3, 1>(0, 6).copy_from(&-self.t);
        ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
        ad[(6, 6)] = 1.0;
        ad
    }
}

/// The sim(3) algebra adjoint `ad_ζ`, so that `Jl(ζ) = Σ ad^k/(k+1)!`.
pub fn sim3_ad(zeta: &Vector7) -> Matrix7 {
    let rho = zeta.fixed_rows::<3>(0).into_owned();
    let phi = zeta.fixed_rows::<3>(3).into_owned();
    let sigma = zeta[6];
    let p = hat(&phi);
    let mut ad = Matrix7::zeros();
    ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&(p + sigma * Matrix3::identity()));
    ad.fixed_view_mut::<3, 3>(0, 3).copy_from(&hat(&rho));
    ad.fixed_view_mut::<3, 1>(0, 6).copy_from(&-rho);
    ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&p);
    ad
}

/// `Σ_k A^k/(k+1)!` (the φ₁ function) by scaling and squaring:
/// φ₁(2A) = φ₁(A)(I + exp(A))/2 and exp(2A) = exp(A)², from a Taylor series at ‖A‖ ≤ 1/4.
fn phi1_matrix(a: &Matrix7) -> Matrix7 {
    let norm = a.abs().row_sum().max();
    let mut squarings = 0;
    let mut scale = 1.0;
    while norm * scale > 0.25 {
        scale *= 0.5;
        squarings += 1;
    }
    let x = a * scale;
    let mut term = Matrix7::identity();
    let mut phi = Matrix7::identity();
    let mut expm = Matrix7::identity();
    for k in 1..20 {
        term = term * x / k as f64; // x^k / k!
        expm += term;
        phi += term / (k + 1) as f64;
    }
    for _ in 0..squarings {
        phi = phi * (Matrix7::identity() + expm) * 0.5;
        expm = expm * expm;
    }
    phi
}

pub fn sim3_left_jacobian(zeta: &Vector7) -> Matrix7 {
    phi1_matrix(&sim3_ad(zeta))
}

pub fn sim3_right_jacobian(zeta: &Vector7) -> Matrix7 {
    sim3_left_jacobian(&-zeta)
}

/// Inverse of a Jacobian; `None` where it is singular (θ = 2π).
fn invert7(m: Matrix7) -> Option<Matrix7> {
    m.lu().try_inverse()
}

pub fn sim3_left_jacobian_inv(zeta: &Vector7) -> Option<Matrix7> {
    invert7(sim3_left_jacobian(zeta))
}

pub fn sim3_right_jacobian_inv(zeta: &Vector7) -> Option<Matrix7> {
    invert7(sim3_right_jacobian(zeta))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / (1.0 + b.abs())
    }

    #[test]
    fn coefficients_are_continuous_at_the_series_switch() {
        for (f, at) in [
            (coef_a as fn(f64) -> f64, SMALL_ANGLE),
            (coef_d, SMALL_ANGLE),
            (coef_b, SERIES_ANGLE),
            (coef_q2, SERIES_ANGLE),
            (coef_q3, SERIES_ANGLE),
        ] {
            let below = f(at * (1.0 - 1e-12));
            let above = f(at * (1.0 + 1e-12));
            assert!(rel(below, above) < 1e-11, "{below} vs {above}");
        }
    }

    #[test]
    fn sim3_w_is_continuous_across_branches() {
        for sigma in [-3.0, -2.0000001, -1e-8, 0.0, 1e-9, 0.3, 1.9999999, 2.0000001, 4.0] {
            let (c0, a0, b0) = sim3_w_coefficients(sigma, 0.5 - 1e-12);
            let (c1, a1, b1) = sim3_w_coefficients(sigma, 0.5 + 1e-12);
            assert!(rel(c0, c1) < 1e-11 && rel(a0, a1) < 1e-11 && rel(b0, b1) < 1e-11);
        }
    }

    #[test]
    fn sim3_w_reduces_to_se3_at_zero_scale() {
        let phi = Vector3::new(0.3, -1.2, 0.7);
        let d = (sim3_w(0.0, &phi) - so3_left_jacobian(&phi)).abs().max();
        assert!(d < 1e-14, "{d}");
    }
}
