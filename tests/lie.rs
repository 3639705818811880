//! Lie-group and projection maths of the Rust core, pinned by identities and finite differences.

use mambavo_core::camera::{project_inverse_depth, project_point, Pinhole};
use mambavo_core::lie::{self, hat, Matrix7, Sim3, Vector7, SE3, SO3};
use nalgebra::{Matrix3, Matrix6, Vector2, Vector3, Vector6};

/// Small deterministic generator (xorshift64*), so the tests need no extra crate.
struct Rng(u64);

impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545F4914F6CDD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn sym(&mut self, scale: f64) -> f64 {
        scale * (2.0 * self.uniform() - 1.0)
    }
    fn v3(&mut self, scale: f64) -> Vector3<f64> {
        Vector3::new(self.sym(scale), self.sym(scale), self.sym(scale))
    }
    /// Rotation vector of a given angle in a random direction.
    fn rotvec(&mut self, angle: f64) -> Vector3<f64> {
        self.v3(1.0).normalize() * angle
    }
}

const ANGLES: [f64; 9] = [0.0, 1e-12, 1e-7, 1e-3, 0.00999, 0.0101, 0.7, 2.5, std::f64::consts::PI - 1e-7];

fn max_abs<const R: usize, const C: usize>(m: &nalgebra::SMatrix<f64, R, C>) -> f64 {
    m.abs().max()
}

#[test]
fn so3_exp_matches_rodrigues_and_log_inverts_it() {
    let mut rng = Rng(7);
    for &angle in &ANGLES {
        let phi = rng.rotvec(angle);
        let r = SO3::exp(&phi).matrix();
        let k = hat(&phi);
        let rodrigues = if angle == 0.0 {
            Matrix3::identity()
        } else {
            Matrix3::identity() + angle.sin() / angle * k + (1.0 - angle.cos()) / (angle * angle) * k * k
        };
        assert!(max_abs(&(r - rodrigues)) < 1e-14, "angle {angle}");
        let back = SO3::exp(&phi).log();
        assert!((back - phi).norm() < 1e-12 * (1.0 + angle), "angle {angle}: {back} vs {phi}");
        // Matrix round trip through Shepperd's method.
        let q = SO3::from_matrix(&r);
        assert!(max_abs(&(q.matrix() - r)) < 1e-14);
    }
}

#[test]
fn log_is_stable_near_pi_and_quaternion_sign_free() {
    let mut rng = Rng(11);
    let phi = rng.rotvec(std::f64::consts::PI - 1e-9);
    let q = SO3::exp(&phi);
    let neg = SO3 { q: -q.q };
    assert!((q.log() - phi).norm() < 1e-9);
    assert!((neg.log() - phi).norm() < 1e-9);
}

#[test]
fn se3_and_sim3_round_trips_and_group_laws() {
    let mut rng = Rng(3);
    for &angle in &ANGLES {
        for sigma in [0.0, 1e-9, -0.3, 2.5, -4.0] {
            let rho = rng.v3(2.0);
            let phi = rng.rotvec(angle);
            let xi = Vector6::new(rho.x, rho.y, rho.z, phi.x, phi.y, phi.z);
            let t = SE3::exp(&xi);
            assert!((t.log() - xi).norm() < 1e-11, "se3 angle {angle}");
            let mut zeta = Vector7::zeros();
            zeta.fixed_rows_mut::<6>(0).copy_from(&xi);
            zeta[6] = sigma;
            let s = Sim3::exp(&zeta);
            assert!((s.log() - zeta).norm() < 1e-10, "sim3 angle {angle} sigma {sigma}: {}", (s.log() - zeta).norm());
            // Group laws: T T⁻¹ = I, action of a composition.
            let p = rng.v3(3.0);
            let u = SE3::exp(&Vector6::new(0.3, 0.1, -0.2, 0.2, -0.4, 0.1));
            assert!((t.compose(&u).act(&p) - t.act(&u.act(&p))).norm() < 1e-12);
            assert!((t.compose(&t.inverse()).act(&p) - p).norm() < 1e-12);
            let v = Sim3::exp(&Vector7::from_column_slice(&[0.1, 0.2, 0.3, -0.1, 0.2, 0.3, 0.4]));
            assert!((s.compose(&v).act(&p) - s.act(&v.act(&p))).norm() < 1e-10 * s.s.max(1.0));
            assert!((s.compose(&s.inverse()).act(&p) - p).norm() < 1e-11 * (1.0 + p.norm()));
        }
    }
}

/// exp of the Sim(3) hat matrix by a plain Taylor series with scaling and squaring.
fn expm4(a: &nalgebra::Matrix4<f64>) -> nalgebra::Matrix4<f64> {
    let s = 8;
    let x = a / f64::from(1 << s);
    let mut term = nalgebra::Matrix4::identity();
    let mut e = nalgebra::Matrix4::identity();
    for k in 1..25 {
        term = term * x / k as f64;
        e += term;
    }
    for _ in 0..s {
        e = e * e;
    }
    e
}

#[test]
fn sim3_exp_matches_the_matrix_exponential() {
    let mut rng = Rng(5);
    for &angle in &ANGLES {
        for sigma in [0.0, 1e-7, 0.4, -2.2, 3.0] {
            let rho = rng.v3(1.0);
            let phi = rng.rotvec(angle);
            let mut h = nalgebra::Matrix4::zeros();
            h.fixed_view_mut::<3, 3>(0, 0).copy_from(&(hat(&phi) + sigma * Matrix3::identity()));
            h.fixed_view_mut::<3, 1>(0, 3).copy_from(&rho);
            let m = expm4(&h);
            let zeta = Vector7::from_column_slice(&[rho.x, rho.y, rho.z, phi.x, phi.y, phi.z, sigma]);
            let s = Sim3::exp(&zeta);
            let sr = s.s * s.rot.matrix();
            let err_r = max_abs(&(sr - m.fixed_view::<3, 3>(0, 0)));
            let err_t = (s.t - m.fixed_view::<3, 1>(0, 3)).norm();
            assert!(err_r < 1e-12 * s.s.max(1.0) && err_t < 1e-12 * s.s.max(1.0),
                "angle {angle} sigma {sigma}: {err_r} {err_t}");
        }
    }
}

#[test]
fn adjoints_conjugate_the_exponential() {
    let mut rng = Rng(9);
    let t = SE3::exp(&Vector6::new(0.5, -1.0, 2.0, 0.3, 0.9, -1.4));
    let xi = Vector6::new(rng.sym(1.0), rng.sym(1.0), rng.sym(1.0), 0.2, -0.1, 0.3);
    let lhs = t.compose(&SE3::exp(&xi)).compose(&t.inverse());
    let rhs = SE3::exp(&(t.adjoint() * xi));
    assert!((lhs.log() - rhs.log()).norm() < 1e-12);

    let s = Sim3::exp(&Vector7::from_column_slice(&[0.5, -1.0, 2.0, 0.3, 0.9, -1.4, 0.7]));
    let zeta = Vector7::from_column_slice(&[0.3, 0.1, -0.4, 0.2, -0.1, 0.3, -0.2]);
    let lhs = s.compose(&Sim3::exp(&zeta)).compose(&s.inverse());
    let rhs = Sim3::exp(&(s.adjoint() * zeta));
    assert!((lhs.log() - rhs.log()).norm() < 1e-12);
}

/// Central differences of `δ ↦ log(exp(x + δ) exp(x)⁻¹)` (left Jacobian).
fn fd_left_se3(xi: &Vector6<f64>) -> Matrix6<f64> {
    let h = 1e-6;
    let base_inv = SE3::exp(xi).inverse();
    let mut j = Matrix6::zeros();
    for k in 0..6 {
        let mut d = Vector6::zeros();
        d[k] = h;
        let plus = SE3::exp(&(xi + d)).compose(&base_inv).log();
        let minus = SE3::exp(&(xi - d)).compose(&base_inv).log();
        j.set_column(k, &((plus - minus) / (2.0 * h)));
    }
    j
}

fn fd_left_sim3(zeta: &Vector7) -> Matrix7 {
    let h = 1e-6;
    let base_inv = Sim3::exp(zeta).inverse();
    let mut j = Matrix7::zeros();
    for k in 0..7 {
        let mut d = Vector7::zeros();
        d[k] = h;
        let plus = Sim3::exp(&(zeta + d)).compose(&base_inv).log();
        let minus = Sim3::exp(&(zeta - d)).compose(&base_inv).log();
        j.set_column(k, &((plus - minus) / (2.0 * h)));
    }
    j
}

#[test]
fn jacobians_equal_finite_differences_and_invert() {
    let mut rng = Rng(13);
    for &angle in &[0.0, 1e-5, 0.005, 0.3, 1.7, 3.0] {
        let phi = rng.rotvec(angle);
        let rho = rng.v3(1.5);
        let xi = Vector6::new(rho.x, rho.y, rho.z, phi.x, phi.y, phi.z);
        let jl = lie::se3_left_jacobian(&xi);
        assert!(max_abs(&(jl - fd_left_se3(&xi))) < 1e-7, "se3 Jl at {angle}");
        assert!(max_abs(&(jl * lie::se3_left_jacobian_inv(&xi) - Matrix6::identity())) < 1e-12);
        let jr = lie::se3_right_jacobian(&xi);
        assert!(max_abs(&(jr * lie::se3_right_jacobian_inv(&xi) - Matrix6::identity())) < 1e-12);
        // Jr(x) = Ad(exp(x))⁻¹ Jl(x).
        let ad_inv = SE3::exp(&xi).inverse().adjoint();
        assert!(max_abs(&(jr - ad_inv * jl)) < 1e-12);
        let so3_jl = lie::so3_left_jacobian(&phi);
        assert!(max_abs(&(so3_jl * lie::so3_left_jacobian_inv(&phi) - Matrix3::identity())) < 1e-12);
        for sigma in [0.0, 0.2, -1.3] {
            let zeta = Vector7::from_column_slice(&[rho.x, rho.y, rho.z, phi.x, phi.y, phi.z, sigma]);
            let jl = lie::sim3_left_jacobian(&zeta);
            assert!(max_abs(&(jl - fd_left_sim3(&zeta))) < 1e-7, "sim3 Jl at {angle}, {sigma}");
            let inv = lie::sim3_left_jacobian_inv(&zeta).expect("invertible");
            assert!(max_abs(&(jl * inv - Matrix7::identity())) < 1e-11);
            if sigma == 0.0 {
                // Sim(3) with σ = 0 contains the SE(3) Jacobian as its leading 6×6 block.
                let block = jl.fixed_view::<6, 6>(0, 0).into_owned();
                assert!(max_abs(&(block - lie::se3_left_jacobian(&xi))) < 1e-12);
            }
        }
    }
}

#[test]
fn projection_jacobians_equal_finite_differences() {
    let k = Pinhole { fx: 320.0, fy: 310.0, cx: 320.0, cy: 240.0 };
    let k2 = Pinhole { fx: 300.0, fy: 305.0, cx: 310.0, cy: 230.0 };
    let pose = SE3::exp(&Vector6::new(0.1, -0.2, 0.3, 0.05, -0.1, 0.2));
    let x = Vector3::new(0.4, -0.3, 4.0);
    let pr = project_point(&pose, &k, &x);
    let h = 1e-6;
    for a in 0..6 {
        let mut d = Vector6::zeros();
        d[a] = h;
        let plus = project_point(&SE3::exp(&d).compose(&pose), &k, &x).pixel;
        let minus = project_point(&SE3::exp(&-d).compose(&pose), &k, &x).pixel;
        let col = (plus - minus) / (2.0 * h);
        assert!((col - pr.d_pose.column(a)).norm() < 1e-5, "pose column {a}");
    }
    for a in 0..3 {
        let mut d = Vector3::zeros();
        d[a] = h;
        let col = (project_point(&pose, &k, &(x + d)).pixel - project_point(&pose, &k, &(x - d)).pixel) / (2.0 * h);
        assert!((col - pr.d_point.column(a)).norm() < 1e-5);
    }

    let host = SE3::exp(&Vector6::new(-0.2, 0.1, 0.05, 0.1, 0.2, -0.1));
    let uv = Vector2::new(200.0, 150.0);
    let rho = 0.25;
    let r = project_inverse_depth(&host, &pose, &k, &k2, &uv, rho);
    // Depth agrees with explicit back-projection through the world.
    let xh = k.bearing(uv.x, uv.y) / rho;
    let xw = host.inverse().act(&xh);
    let direct = project_point(&pose, &k2, &xw);
    assert!((direct.pixel - r.pixel).norm() < 1e-10 && (direct.depth - r.depth).abs() < 1e-10);
    for a in 0..6 {
        let mut d = Vector6::zeros();
        d[a] = h;
        let f = |hp: &SE3, tp: &SE3| project_inverse_depth(hp, tp, &k, &k2, &uv, rho).pixel;
        let col_t = (f(&host, &SE3::exp(&d).compose(&pose)) - f(&host, &SE3::exp(&-d).compose(&pose))) / (2.0 * h);
        let col_h = (f(&SE3::exp(&d).compose(&host), &pose) - f(&SE3::exp(&-d).compose(&host), &pose)) / (2.0 * h);
        assert!((col_t - r.d_target.column(a)).norm() < 1e-5, "target column {a}");
        assert!((col_h - r.d_host.column(a)).norm() < 1e-5, "host column {a}");
    }
    let f = |z: f64| project_inverse_depth(&host, &pose, &k, &k2, &uv, z).pixel;
    let col = (f(rho + h) - f(rho - h)) / (2.0 * h);
    assert!((col - r.d_inverse_depth).norm() < 1e-5);
}
