//! Minimal absolute pose from three bearing vectors, after the structure of Lambda Twist
//! (Persson & Nordberg, ECCV 2018): the three distance constraints are quadrics in the
//! depths Λ = (λ₁, λ₂, λ₃); a real root γ of a cubic makes a pencil member `D₁ + γ D₂`
//! degenerate, its zero set is a pair of planes through the origin, and on each plane a
//! second quadric leaves a binary quadratic. Every step is a closed form; the depths are
//! polished by Gauss–Newton and the pose follows from two orthonormal triads.
//!
//! With `P_i = λ_i y_i` (y unit bearings) the constraints are
//! `‖P_i − P_j‖² = λ_i² + λ_j² − 2 b_ij λ_i λ_j = a_ij = ‖X_i − X_j‖²`.

use nalgebra::{Matrix3, Vector3};

/// A candidate pose `(R, t)` with `λ_i y_i = R X_i + t`.
pub type Candidate = (Matrix3<f64>, Vector3<f64>);

/// Real roots of `c3 x³ + c2 x² + c1 x + c0` (c3 ≠ 0), polished by Newton's method.
pub(crate) fn cubic_roots(c3: f64, c2: f64, c1: f64, c0: f64) -> ([f64; 3], usize) {
    let (a, b, c) = (c2 / c3, c1 / c3, c0 / c3);
    let q = (a * a - 3.0 * b) / 9.0;
    let r = (2.0 * a * a * a - 9.0 * a * b + 27.0 * c) / 54.0;
    let mut roots = [0.0; 3];
    let n;
    if r * r < q * q * q {
        let theta = (r / (q * q * q).sqrt()).clamp(-1.0, 1.0).acos();
        let s = -2.0 * q.sqrt();
        let tau = 2.0 * std::f64::consts::PI;
        roots[0] = s * (theta / 3.0).cos() - a / 3.0;
        roots[1] = s * ((theta + tau) / 3.0).cos() - a / 3.0;
        roots[2] = s * ((theta - tau) / 3.0).cos() - a / 3.0;
        n = 3;
    } else {
        let big = -r.signum() * (r.abs() + (r * r - q * q * q).sqrt()).cbrt();
        let small = if big != 0.0 { q / big } else { 0.0 };
        roots[0] = big + small - a / 3.0;
        n = 1;
    }
    for x in roots.iter_mut().take(n) {
        for _ in 0..2 {
            let f = ((*x + a) * *x + b) * *x + c;
            let df = (3.0 * *x + 2.0 * a) * *x + b;
            if df != 0.0 {
                *x -= f / df;
            }
        }
    }
    (roots, n)
}

/// The (up to two) real projective roots `(α, β)` of `A α² + 2B αβ + C β²`, or none when
/// the form is definite. `tol` absorbs a slightly negative discriminant.
fn binary_roots(a: f64, b: f64, c: f64, tol: f64) -> Option<[(f64, f64); 2]> {
    let mut disc = b * b - a * c;
    if disc < 0.0 {
        if disc < -tol * (b * b + a.abs() * c.abs()) {
            return None;
        }
        disc = 0.0;
    }
    let s = disc.sqrt();
    let q = -(b + if b >= 0.0 { s } else { -s });
    if q == 0.0 {
        // b = 0 and disc = 0: a·c = 0.
        return Some(if a.abs() >= c.abs() { [(0.0, 1.0); 2] } else { [(1.0, 0.0); 2] });
    }
    // Roots α/β = q/A and α/β = C/q, written projectively.
    Some([(q, a), (c, q)])
}

fn adjugate_sym(m: &Matrix3<f64>) -> Matrix3<f64> {
    let c00 = m[(1, 1)] * m[(2, 2)] - m[(1, 2)] * m[(2, 1)];
    let c01 = m[(1, 2)] * m[(2, 0)] - m[(1, 0)] * m[(2, 2)];
    let c02 = m[(1, 0)] * m[(2, 1)] - m[(1, 1)] * m[(2, 0)];
    let c11 = m[(0, 0)] * m[(2, 2)] - m[(0, 2)] * m[(2, 0)];
    let c12 = m[(0, 1)] * m[(2, 0)] - m[(0, 0)] * m[(2, 1)];
    let c22 = m[(0, 0)] * m[(1, 1)] - m[(0, 1)] * m[(1, 0)];
    Matrix3::new(c00, c01, c02, c01, c11, c12, c02, c12, c22)
}

fn trace_product(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    a.component_mul(&b.transpose()).sum()
}

/// The null vector of a rank-2 symmetric matrix: the longest cross product of two rows.
fn null_vector(m: &Matrix3<f64>) -> Option<Vector3<f64>> {
    let r0 = Vector3::new(m[(0, 0)], m[(0, 1)], m[(0, 2)]);
    let r1 = Vector3::new(m[(1, 0)], m[(1, 1)], m[(1, 2)]);
    let r2 = Vector3::new(m[(2, 0)], m[(2, 1)], m[(2, 2)]);
    let cands = [r0.cross(&r1), r0.cross(&r2), r1.cross(&r2)];
    let best = cands
        .iter()
        .max_by(|a, b| a.norm_squared().total_cmp(&b.norm_squared()))
        .copied()?;
    let n = best.norm();
    let scale = m.norm_squared();
    if n == 0.0 || n * n < 1e-24 * scale * scale {
        None
    } else {
        Some(best / n)
    }
}

/// A unit vector orthogonal to the unit vector `e`.
fn orthogonal(e: &Vector3<f64>) -> Vector3<f64> {
    let axis = if e.x.abs() < 0.57 {
        Vector3::x()
    } else if e.y.abs() < 0.57 {
        Vector3::y()
    } else {
        Vector3::z()
    };
    e.cross(&axis).normalize()
}

fn quad(m: &Matrix3<f64>, u: &Vector3<f64>, v: &Vector3<f64>) -> f64 {
    u.dot(&(m * v))
}

/// Orthonormal triad from three points: first axis along p1 − p0, third along the normal.
fn triad(p0: &Vector3<f64>, p1: &Vector3<f64>, p2: &Vector3<f64>) -> Option<Matrix3<f64>> {
    let e1 = (p1 - p0).try_normalize(0.0)?;
    let n = (p1 - p0).cross(&(p2 - p0)).try_normalize(0.0)?;
    let e2 = n.cross(&e1);
    Some(Matrix3::from_columns(&[e1, e2, n]))
}

/// A singular member of the pencil: null vector `e3`, an orthonormal basis `(u, v)` of
/// `e3⊥`, the restriction `bq = [uᵀDu, uᵀDv, vᵀDv]` and its indefiniteness `score`.
struct DegenerateConic {
    score: f64,
    e3: Vector3<f64>,
    u: Vector3<f64>,
    v: Vector3<f64>,
    bq: [f64; 3],
}

/// Solves P3P: all poses with `λ_i y_i = R X_i + t`, λ_i > 0, for three bearing vectors `y`
/// (any length, pointing forward along the rays) and three world points `x`. Candidates are
/// appended to `out` (cleared first); none for collinear world points.
pub fn p3p(y: &[Vector3<f64>; 3], x: &[Vector3<f64>; 3], out: &mut Vec<Candidate>) {
    out.clear();
    let (Some(y0), Some(y1), Some(y2)) =
        (y[0].try_normalize(0.0), y[1].try_normalize(0.0), y[2].try_normalize(0.0))
    else {
        return;
    };
    let y = [y0, y1, y2];
    let b12 = y[0].dot(&y[1]);
    let b13 = y[0].dot(&y[2]);
    let b23 = y[1].dot(&y[2]);
    let d12 = x[0] - x[1];
    let d13 = x[0] - x[2];
    let a12 = d12.norm_squared();
    let a13 = d13.norm_squared();
    let a23 = (x[1] - x[2]).norm_squared();
    if d12.cross(&d13).norm_squared() <= 1e-20 * a12 * a13 || a23 == 0.0 {
        return;
    }
    let m12 = Matrix3::new(1.0, -b12, 0.0, -b12, 1.0, 0.0, 0.0, 0.0, 0.0);
    let m13 = Matrix3::new(1.0, 0.0, -b13, 0.0, 0.0, 0.0, -b13, 0.0, 1.0);
    let m23 = Matrix3::new(0.0, 0.0, 0.0, 0.0, 1.0, -b23, 0.0, -b23, 1.0);
    // Λᵀ D Λ = 0 for both (the distances cancel); scaled to unit norm.
    let d1 = m12 * a23 - m23 * a12;
    let d2 = m13 * a23 - m23 * a13;
    let d1 = d1 / d1.norm();
    let d2 = d2 / d2.norm();

    // det(D1 + γ D2) = c3 γ³ + c2 γ² + c1 γ + c0; solved in γ or in 1/γ, whichever has
    // the larger leading coefficient (a cubic always has a real root).
    let c3 = d2.determinant();
    let c2 = trace_product(&d1, &adjugate_sym(&d2));
    let c1 = trace_product(&adjugate_sym(&d1), &d2);
    let c0 = d1.determinant();
    let (roots, nroots, reversed) = if c3.abs() >= c0.abs() {
        let (r, n) = cubic_roots(c3, c2, c1, c0);
        (r, n, false)
    } else {
        let (r, n) = cubic_roots(c0, c1, c2, c3);
        (r, n, true)
    };

    // Among the real roots take the one whose degenerate conic is the most clearly a pair
    // of real planes: the indefiniteness −det(B)/‖B‖² of its restriction to e3⊥.
    let mut best: Option<DegenerateConic> = None;
    for &g in roots.iter().take(nroots) {
        let d0 = if reversed { d1 * g + d2 } else { d1 + d2 * g };
        let Some(e3) = null_vector(&d0) else { continue };
        let u = orthogonal(&e3);
        let v = e3.cross(&u);
        let bq = [quad(&d0, &u, &u), quad(&d0, &u, &v), quad(&d0, &v, &v)];
        let norm2 = bq[0] * bq[0] + 2.0 * bq[1] * bq[1] + bq[2] * bq[2];
        if norm2 == 0.0 {
            continue;
        }
        let score = (bq[1] * bq[1] - bq[0] * bq[2]) / norm2;
        if best.as_ref().is_none_or(|b| score > b.score) {
            best = Some(DegenerateConic { score, e3, u, v, bq });
        }
    }
    let Some(DegenerateConic { score, e3, u, v, bq }) = best else { return };

    // Candidate directions of Λ.
    let mut dirs: [Vector3<f64>; 4] = [Vector3::zeros(); 4];
    let mut ndirs = 0;
    let sum_m = m12 + m13 + m23;
    let push_plane = |l: Vector3<f64>, dirs: &mut [Vector3<f64>; 4], ndirs: &mut usize| {
        // Restrict the larger of D1, D2 to span(e3, l) and solve the binary quadratic.
        let c_1 = [quad(&d1, &e3, &e3), quad(&d1, &e3, &l), quad(&d1, &l, &l)];
        let c_2 = [quad(&d2, &e3, &e3), quad(&d2, &e3, &l), quad(&d2, &l, &l)];
        let n1 = c_1[0] * c_1[0] + 2.0 * c_1[1] * c_1[1] + c_1[2] * c_1[2];
        let n2 = c_2[0] * c_2[0] + 2.0 * c_2[1] * c_2[1] + c_2[2] * c_2[2];
        let c = if n1 >= n2 { c_1 } else { c_2 };
        if let Some(rs) = binary_roots(c[0], c[1], c[2], 1e-10) {
            for (al, be) in rs {
                if *ndirs < 4 {
                    dirs[*ndirs] = e3 * al + l * be;
                    *ndirs += 1;
                }
            }
        }
    };
    if score >= -1e-10 {
        match binary_roots(bq[0], bq[1], bq[2], 1e-8) {
            Some(rs) => {
                for (al, be) in rs {
                    let l = u * al + v * be;
                    let Some(l) = l.try_normalize(0.0) else { continue };
                    push_plane(l, &mut dirs, &mut ndirs);
                }
            }
            None => {
                dirs[0] = e3;
                ndirs = 1;
            }
        }
    } else {
        // Definite restriction: the zero set of D0 is the line through e3.
        dirs[0] = e3;
        ndirs = 1;
    }

    let Some(world) = triad(&x[0], &x[1], &x[2]) else { return };
    let xm = (x[0] + x[1] + x[2]) / 3.0;
    let asum = a12 + a13 + a23;
    for d in dirs.iter().take(ndirs) {
        let d = if d.sum() < 0.0 { -d } else { *d };
        if d.min() <= 0.0 {
            continue;
        }
        let den = d.dot(&(sum_m * d));
        if den <= 0.0 {
            continue;
        }
        let mut l = d * (asum / den).sqrt();
        // Gauss–Newton on the three distance equations.
        for _ in 0..3 {
            let f = Vector3::new(
                l.x * l.x + l.y * l.y - 2.0 * b12 * l.x * l.y - a12,
                l.x * l.x + l.z * l.z - 2.0 * b13 * l.x * l.z - a13,
                l.y * l.y + l.z * l.z - 2.0 * b23 * l.y * l.z - a23,
            );
            if f.amax() <= 1e-15 * asum {
                break;
            }
            let j = Matrix3::new(
                2.0 * (l.x - b12 * l.y),
                2.0 * (l.y - b12 * l.x),
                0.0,
                2.0 * (l.x - b13 * l.z),
                0.0,
                2.0 * (l.z - b13 * l.x),
                0.0,
                2.0 * (l.y - b23 * l.z),
                2.0 * (l.z - b23 * l.y),
            );
            match j.try_inverse() {
                Some(ji) => l -= ji * f,
                None => break,
            }
        }
        if l.min() <= 0.0 || !l.iter().all(|v| v.is_finite()) {
            continue;
        }
        let p = [y[0] * l.x, y[1] * l.y, y[2] * l.z];
        let Some(cam) = triad(&p[0], &p[1], &p[2]) else { continue };
        let r = cam * world.transpose();
        let pm = (p[0] + p[1] + p[2]) / 3.0;
        let t = pm - r * xm;
        out.push((r, t));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lie::SO3;

    #[test]
    fn cubic_roots_are_roots() {
        for (c3, c2, c1, c0) in [(1.0, -6.0, 11.0, -6.0), (2.0, 0.0, 0.0, -16.0), (1.0, 0.0, 1.0, 1.0)]
        {
            let (r, n) = cubic_roots(c3, c2, c1, c0);
            assert!(n >= 1);
            for x in r.iter().take(n) {
                let f: f64 = c3 * x * x * x + c2 * x * x + c1 * x + c0;
                assert!(f.abs() < 1e-12, "{x}: {f}");
            }
        }
    }

    #[test]
    fn recovers_a_known_pose() {
        let rot = SO3::exp(&Vector3::new(0.3, -0.5, 0.2)).matrix();
        let t = Vector3::new(0.1, -0.3, 4.0);
        let x = [Vector3::new(-1.0, 0.5, 0.3), Vector3::new(1.2, 0.1, -0.4), Vector3::new(0.2, -1.1, 0.8)];
        let y = x.map(|p| rot * p + t);
        let mut out = Vec::new();
        p3p(&y, &x, &mut out);
        assert!(!out.is_empty());
        let best = out
            .iter()
            .map(|(r, tt)| (r - rot).abs().max() + (tt - t).abs().max())
            .fold(f64::INFINITY, f64::min);
        assert!(best < 1e-10, "{best}");
    }
}
