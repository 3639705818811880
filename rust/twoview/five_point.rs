//! The five-point essential-matrix solver (Nistér 2004, in the Gröbner-basis form of
//! Stewénius, Engels & Nistér 2006): E lies in the 4-D null space of the five epipolar
//! constraints, `E = x X + y Y + z Z + W`; the ten cubic constraints `det E = 0` and
//! `2 E Eᵀ E − tr(E Eᵀ) E = 0` are reduced by elimination, and the action matrix of `x` on
//! the quotient basis `[x², xy, xz, y², yz, z², x, y, z, 1]` gives the (up to ten) solutions
//! as its real eigenvalues.

use nalgebra::{Matrix3, SMatrix, SVector, Schur};

/// Orthonormal basis of the null space of the `R × 9` matrix whose rows are `rows`
/// (Householder QR of its transpose), as `9 − R` vectors.
pub(crate) fn null_space<const R: usize, const N: usize>(rows: &[[f64; 9]; R]) -> [[f64; 9]; N] {
    debug_assert_eq!(R + N, 9);
    let mut a = SMatrix::<f64, 9, R>::zeros();
    for (j, row) in rows.iter().enumerate() {
        for (i, v) in row.iter().enumerate() {
            a[(i, j)] = *v;
        }
    }
    let mut vs: [SVector<f64, 9>; R] = [SVector::zeros(); R];
    for k in 0..R {
        let mut v = SVector::<f64, 9>::zeros();
        let mut norm = 0.0;
        for i in k..9 {
            v[i] = a[(i, k)];
            norm += v[i] * v[i];
        }
        let norm = norm.sqrt();
        v[k] += if v[k] >= 0.0 { norm } else { -norm };
        let vn = v.norm_squared();
        if vn > 0.0 {
            v /= vn.sqrt();
            for j in k..R {
                let col = a.column(j).into_owned();
                let d = v.dot(&col);
                for i in k..9 {
                    a[(i, j)] -= 2.0 * d * v[i];
                }
            }
        }
        vs[k] = v;
    }
    let mut out = [[0.0; 9]; N];
    for (o, slot) in out.iter_mut().enumerate() {
        let mut e = SVector::<f64, 9>::zeros();
        e[R + o] = 1.0;
        for v in vs.iter().rev() {
            let d = v.dot(&e);
            e -= 2.0 * d * v;
        }
        slot.copy_from_slice(e.as_slice());
    }
    out
}

/// Linear polynomial in (x, y, z): coefficients of `[x, y, z, 1]`.
type Lin = [f64; 4];
/// Quadratic: `[x², xy, xz, y², yz, z², x, y, z, 1]`.
type Quad = [f64; 10];
/// Cubic, graded reverse-lexicographic order:
/// `[x³, x²y, x²z, xy², xyz, xz², y³, y²z, yz², z³, x², xy, xz, y², yz, z², x, y, z, 1]`.
type Cubic = [f64; 20];

const QUAD_EXP: [[u8; 3]; 10] = [
    [2, 0, 0],
    [1, 1, 0],
    [1, 0, 1],
    [0, 2, 0],
    [0, 1, 1],
    [0, 0, 2],
    [1, 0, 0],
    [0, 1, 0],
    [0, 0, 1],
    [0, 0, 0],
];
const LIN_EXP: [[u8; 3]; 4] = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]];

const fn cubic_index(e: [u8; 3]) -> usize {
    match e {
        [3, 0, 0] => 0,
        [2, 1, 0] => 1,
        [2, 0, 1] => 2,
        [1, 2, 0] => 3,
        [1, 1, 1] => 4,
        [1, 0, 2] => 5,
        [0, 3, 0] => 6,
        [0, 2, 1] => 7,
        [0, 1, 2] => 8,
        [0, 0, 3] => 9,
        [2, 0, 0] => 10,
        [1, 1, 0] => 11,
        [1, 0, 1] => 12,
        [0, 2, 0] => 13,
        [0, 1, 1] => 14,
        [0, 0, 2] => 15,
        [1, 0, 0] => 16,
        [0, 1, 0] => 17,
        [0, 0, 1] => 18,
        _ => 19,
    }
}

const fn quad_lin_table() -> [[usize; 4]; 10] {
    let mut t = [[0usize; 4]; 10];
    let mut i = 0;
    while i < 10 {
        let mut j = 0;
        while j < 4 {
            let q = QUAD_EXP[i];
            let l = LIN_EXP[j];
            t[i][j] = cubic_index([q[0] + l[0], q[1] + l[1], q[2] + l[2]]);
            j += 1;
        }
        i += 1;
    }
    t
}
const QUAD_LIN: [[usize; 4]; 10] = quad_lin_table();

fn mul_lin(a: &Lin, b: &Lin) -> Quad {
    [
        a[0] * b[0],
        a[0] * b[1] + a[1] * b[0],
        a[0] * b[2] + a[2] * b[0],
        a[1] * b[1],
        a[1] * b[2] + a[2] * b[1],
        a[2] * b[2],
        a[0] * b[3] + a[3] * b[0],
        a[1] * b[3] + a[3] * b[1],
        a[2] * b[3] + a[3] * b[2],
        a[3] * b[3],
    ]
}

fn add_quad_lin(out: &mut Cubic, q: &Quad, l: &Lin, scale: f64) {
    for i in 0..10 {
        if q[i] == 0.0 {
            continue;
        }
        for j in 0..4 {
            out[QUAD_LIN[i][j]] += scale * q[i] * l[j];
        }
    }
}

fn sub_quad(a: &Quad, b: &Quad) -> Quad {
    std::array::from_fn(|i| a[i] - b[i])
}

/// Essential matrices `E` (up to ten) with `q2ᵢᵀ E q1ᵢ = 0` for five correspondences of
/// homogeneous normalised image points (or bearing vectors) `q1`, `q2`. Appended to `out`
/// (cleared first).
pub fn five_point(q1: &[nalgebra::Vector3<f64>; 5], q2: &[nalgebra::Vector3<f64>; 5], out: &mut Vec<Matrix3<f64>>) {
    out.clear();
    let mut rows = [[0.0; 9]; 5];
    for (k, row) in rows.iter_mut().enumerate() {
        for r in 0..3 {
            for c in 0..3 {
                row[3 * r + c] = q2[k][r] * q1[k][c];
            }
        }
    }
    let basis: [[f64; 9]; 4] = null_space::<5, 4>(&rows);
    // E_rc as a linear polynomial in (x, y, z).
    let e: [[Lin; 3]; 3] = std::array::from_fn(|r| {
        std::array::from_fn(|c| {
            let k = 3 * r + c;
            [basis[0][k], basis[1][k], basis[2][k], basis[3][k]]
        })
    });

    let mut m = SMatrix::<f64, 10, 20>::zeros();
    // det E.
    let mut det = [0.0; 20];
    let minor = |a: (usize, usize), b: (usize, usize), c: (usize, usize), d: (usize, usize)| {
        sub_quad(&mul_lin(&e[a.0][a.1], &e[b.0][b.1]), &mul_lin(&e[c.0][c.1], &e[d.0][d.1]))
    };
    add_quad_lin(&mut det, &minor((1, 1), (2, 2), (1, 2), (2, 1)), &e[0][0], 1.0);
    add_quad_lin(&mut det, &minor((1, 0), (2, 2), (1, 2), (2, 0)), &e[0][1], -1.0);
    add_quad_lin(&mut det, &minor((1, 0), (2, 1), (1, 1), (2, 0)), &e[0][2], 1.0);
    for (j, v) in det.iter().enumerate() {
        m[(0, j)] = *v;
    }
    // E Eᵀ (symmetric) and its trace.
    let mut eet = [[[0.0; 10]; 3]; 3];
    for i in 0..3 {
        for j in i..3 {
            let mut s = [0.0; 10];
            for (a, b) in e[i].iter().zip(e[j].iter()) {
                let p = mul_lin(a, b);
                for (a, b) in s.iter_mut().zip(p.iter()) {
                    *a += b;
                }
            }
            eet[i][j] = s;
            eet[j][i] = s;
        }
    }
    let trace: Quad = std::array::from_fn(|k| eet[0][0][k] + eet[1][1][k] + eet[2][2][k]);
    // 2 E Eᵀ E − tr(E Eᵀ) E.
    for i in 0..3 {
        for j in 0..3 {
            let mut c = [0.0; 20];
            for k in 0..3 {
                add_quad_lin(&mut c, &eet[i][k], &e[k][j], 2.0);
            }
            add_quad_lin(&mut c, &trace, &e[i][j], -1.0);
            for (col, v) in c.iter().enumerate() {
                m[(1 + 3 * i + j, col)] = *v;
            }
        }
    }

    // Eliminate the ten cubic monomials: G = A⁻¹ B, so cubicᵢ = −Gᵢ · basis.
    let a = m.fixed_view::<10, 10>(0, 0).into_owned();
    let b = m.fixed_view::<10, 10>(0, 10).into_owned();
    let Some(g) = a.lu().solve(&b) else { return };
    if !g.iter().all(|v| v.is_finite()) {
        return;
    }
    // Action matrix of multiplication by x on [x², xy, xz, y², yz, z², x, y, z, 1].
    let mut act = SMatrix::<f64, 10, 10>::zeros();
    for i in 0..6 {
        for j in 0..10 {
            act[(i, j)] = -g[(i, j)];
        }
    }
    act[(6, 0)] = 1.0;
    act[(7, 1)] = 1.0;
    act[(8, 2)] = 1.0;
    act[(9, 6)] = 1.0;
    let Some(schur) = Schur::try_new(act, 1e-14, 200) else { return };
    let eig = schur.complex_eigenvalues();
    for ev in eig.iter() {
        if ev.im.abs() > 1e-8 * (1.0 + ev.re.abs()) {
            continue;
        }
        let x = ev.re;
        // With v = [x², xy, xz, y², yz, z², x, y, z, 1]: rows 0..6 of (act − x I) v = 0 are
        // linear in u = [y², yz, z², y, z] once x is known.
        let mut lhs = SMatrix::<f64, 6, 5>::zeros();
        let mut rhs = SVector::<f64, 6>::zeros();
        for i in 0..6 {
            // Σ_j act_ij v_j − x v_i = 0, v_0 = x², v_1 = x y, v_2 = x z, v_6 = x, v_9 = 1.
            let mut row = [act[(i, 3)], act[(i, 4)], act[(i, 5)], act[(i, 7)], act[(i, 8)]];
            row[3] += act[(i, 1)] * x;
            row[4] += act[(i, 2)] * x;
            let mut known = act[(i, 0)] * x * x + act[(i, 6)] * x + act[(i, 9)];
            match i {
                0 => known -= x * x * x,
                1 => row[3] -= x * x,
                2 => row[4] -= x * x,
                3 => row[0] -= x,
                4 => row[1] -= x,
                _ => row[2] -= x,
            }
            for (j, v) in row.iter().enumerate() {
                lhs[(i, j)] = *v;
            }
            rhs[i] = -known;
        }
        let normal = lhs.transpose() * lhs;
        let Some(u) = normal.cholesky().map(|c| c.solve(&(lhs.transpose() * rhs))) else {
            continue;
        };
        let (y, z) = (u[3], u[4]);
        let mut em = Matrix3::zeros();
        for r in 0..3 {
            for c in 0..3 {
                let k = 3 * r + c;
                em[(r, c)] = x * basis[0][k] + y * basis[1][k] + z * basis[2][k] + basis[3][k];
            }
        }
        let n = em.norm();
        if n.is_finite() && n > 0.0 {
            out.push(em / n);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lie::{hat, SO3};
    use nalgebra::Vector3;

    #[test]
    fn null_space_is_orthogonal_to_the_rows() {
        let rows = [
            [1.0, 2.0, 0.5, -1.0, 0.0, 3.0, 1.0, 0.2, -0.7],
            [0.3, -1.0, 2.0, 0.0, 1.0, 1.0, -2.0, 0.5, 0.1],
        ];
        let ns: [[f64; 9]; 7] = null_space::<2, 7>(&rows);
        for v in &ns {
            for r in &rows {
                let d: f64 = v.iter().zip(r).map(|(a, b)| a * b).sum();
                assert!(d.abs() < 1e-12);
            }
            let n: f64 = v.iter().map(|a| a * a).sum();
            assert!((n - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn finds_the_true_essential_matrix() {
        let r = SO3::exp(&Vector3::new(0.1, -0.2, 0.05)).matrix();
        let t = Vector3::new(0.5, 0.1, -0.2).normalize();
        let e_true = hat(&t) * r;
        let pts = [
            Vector3::new(0.1, 0.2, 4.0),
            Vector3::new(-1.0, 0.5, 5.0),
            Vector3::new(0.7, -0.8, 3.0),
            Vector3::new(-0.3, -0.4, 6.0),
            Vector3::new(1.2, 1.0, 7.0),
        ];
        let q1 = pts.map(|p| p / p.z);
        let q2 = pts.map(|p| {
            let p2 = r * p + t;
            p2 / p2.z
        });
        let mut out = Vec::new();
        five_point(&q1, &q2, &mut out);
        assert!(!out.is_empty());
        let en = e_true / e_true.norm();
        let best = out.iter().map(|e| (e - en).norm().min((e + en).norm())).fold(f64::INFINITY, f64::min);
        assert!(best < 1e-8, "{best}");
    }
}
