//! Bundle adjustment recovers known poses and points from noisy starts.

use mambavo_core::ba::{self, synthetic, LinearSolver, Options, Points, Problem, Status};
use mambavo_core::lie::SE3;
use nalgebra::Vector3;

struct Scene {
    gt: Problem,
    start: Problem,
}

fn window(n: usize, per_frame: usize, n_fixed: usize, noise_px: f64, outliers: f64, seed: u64) -> Scene {
    let (gt, start) = synthetic::window(n, per_frame, n_fixed, noise_px, outliers, seed);
    Scene { gt, start }
}

fn pose_errors(a: &[SE3], b: &[SE3]) -> (f64, f64) {
    let mut rot: f64 = 0.0;
    let mut trans: f64 = 0.0;
    for (x, y) in a.iter().zip(b) {
        let d = x.compose(&y.inverse()).log();
        trans = trans.max(Vector3::new(d[0], d[1], d[2]).norm());
        rot = rot.max(Vector3::new(d[3], d[4], d[5]).norm());
    }
    (rot, trans)
}

fn depths(p: &Points) -> Vec<f64> {
    match p {
        Points::InverseDepth { inverse_depth, .. } => inverse_depth.clone(),
        Points::World(_) => vec![],
    }
}

#[test]
fn exact_targets_recover_ground_truth() {
    let scene = window(8, 30, 2, 0.0, 0.0, 1);
    let opts = Options { max_iterations: 50, function_tolerance: 0.0, step_tolerance: 1e-14, ..Default::default() };
    let sol = ba::solve(&scene.start, &opts).unwrap();
    let (rot, trans) = pose_errors(&sol.poses, &scene.gt.poses);
    assert!(rot < 1e-8 && trans < 1e-8, "rot {rot} trans {trans} status {:?}", sol.status);
    let d_err = depths(&sol.points)
        .iter()
        .zip(depths(&scene.gt.points))
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(d_err < 1e-8, "{d_err}");
    assert!(sol.final_cost < 1e-12 && sol.initial_cost > 1e3);
}

#[test]
fn pixel_noise_stays_within_bounds_and_beats_ground_truth_cost() {
    let scene = window(10, 40, 2, 1.0, 0.0, 2);
    let sol = ba::solve(&scene.start, &Options::default()).unwrap();
    let (rot, trans) = pose_errors(&sol.poses, &scene.gt.poses);
    // 1 px noise: below 0.1° and 2 cm on a 2.5 m path whose gauge (two fixed poses 0.3 m
    // apart) lets the scale error grow along the window.
    assert!(rot < 0.1f64.to_radians() && trans < 0.02, "rot {rot} trans {trans}");
    let at_gt = ba::solve(&scene.gt, &Options { max_iterations: 0, ..Default::default() }).unwrap();
    assert!(sol.final_cost <= at_gt.initial_cost, "{} vs {}", sol.final_cost, at_gt.initial_cost);
    assert!(matches!(sol.status, Status::Converged));
}

#[test]
fn huber_rejects_gross_outliers() {
    let mut scene = window(10, 40, 2, 1.0, 0.2, 3);
    for e in scene.start.edges.iter_mut() {
        e.huber = 2.0;
    }
    let sol = ba::solve(&scene.start, &Options { max_iterations: 40, ..Default::default() }).unwrap();
    let (rot, trans) = pose_errors(&sol.poses, &scene.gt.poses);
    assert!(rot < 0.15f64.to_radians() && trans < 0.015, "rot {rot} trans {trans}");
    // Without the robust kernel the same data does visibly worse.
    let mut plain = scene.start.clone();
    for e in plain.edges.iter_mut() {
        e.huber = f64::INFINITY;
    }
    let sol_plain = ba::solve(&plain, &Options { max_iterations: 40, ..Default::default() }).unwrap();
    let (_, trans_plain) = pose_errors(&sol_plain.poses, &scene.gt.poses);
    assert!(trans_plain > 2.0 * trans, "{trans_plain} vs {trans}");
}

fn global(n: usize, m: usize, seed: u64) -> (Problem, Problem) {
    synthetic::global(n, m, 0.0, seed)
}

#[test]
fn sparse_and_dense_solvers_agree_on_world_points() {
    let (gt, start) = global(20, 600, 4);
    let opts = Options { max_iterations: 30, function_tolerance: 0.0, step_tolerance: 1e-13, ..Default::default() };
    let dense = ba::solve(&start, &Options { linear_solver: LinearSolver::Dense, ..opts }).unwrap();
    let sparse = ba::solve(&start, &Options { linear_solver: LinearSolver::Sparse, ..opts }).unwrap();
    let (rot, trans) = pose_errors(&sparse.poses, &gt.poses);
    assert!(rot < 1e-8 && trans < 1e-8, "rot {rot} trans {trans}");
    let (rot, trans) = pose_errors(&dense.poses, &sparse.poses);
    assert!(rot < 1e-9 && trans < 1e-9);
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let scene = window(10, 40, 2, 1.0, 0.1, 5);
    // 22 frames × 96 points: ~40k edges, so the per-point passes (chord steps included) run
    // in parallel chunks.
    let big = window(22, 96, 2, 1.0, 0.0, 9);
    let (_, global_start) = global(80, 2000, 8);
    for (problem, solver) in
        [(&scene.start, LinearSolver::Dense), (&big.start, LinearSolver::Dense), (&global_start, LinearSolver::Sparse)]
    {
        let opts = Options { linear_solver: solver, ..Default::default() };
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| ba::solve(problem, &opts).unwrap())
        };
        let (a, b) = (run(1), run(3));
        assert_eq!(a.iterations, b.iterations);
        assert_eq!(a.chord_steps, b.chord_steps);
        let (rot, trans) = pose_errors(&a.poses, &b.poses);
        assert!(rot <= 1e-12 && trans <= 1e-12);
        assert!((a.final_cost - b.final_cost).abs() <= 1e-12 * a.final_cost);
    }
}

#[test]
fn cpu_dispatched_builds_give_bit_identical_results() {
    // The AVX2 twins of the fused pass and the point reduction (`mambavo_core::simd`) must
    // not change a bit: no fused multiply-adds, same operation order. Other tests may run
    // meanwhile; with identical builds the switch cannot change their results either.
    let clean = window(10, 96, 2, 1.0, 0.0, 3);
    let outliers = window(10, 40, 2, 1.0, 0.1, 5); // Huber
    let mut chord_steps = 0;
    for problem in [&clean.start, &synthetic::to_world(&clean.start), &outliers.start, &synthetic::to_world(&outliers.start)] {
        let run = |baseline| {
            mambavo_core::simd::set_baseline_only(baseline);
            let sol = ba::solve(problem, &Options::default()).unwrap();
            mambavo_core::simd::set_baseline_only(false);
            sol
        };
        let (twin, baseline) = (run(false), run(true));
        assert!(twin.iterations > 2);
        chord_steps += twin.chord_steps;
        assert_eq!(twin.iterations, baseline.iterations);
        assert_eq!(twin.final_cost.to_bits(), baseline.final_cost.to_bits());
        assert_eq!(twin.poses, baseline.poses);
        assert_eq!(twin.residuals, baseline.residuals);
        match (&twin.points, &baseline.points) {
            (Points::World(a), Points::World(b)) => assert_eq!(a, b),
            (a, b) => assert_eq!(depths(a), depths(b)),
        }
    }
    assert!(chord_steps > 0);
}

#[test]
fn degenerate_inputs_give_a_status_not_nan() {
    // A pose without edges, and points at infinity (ρ = 0, no parallax information).
    let mut scene = window(6, 10, 2, 0.5, 0.0, 6);
    scene.start.edges.retain(|e| e.frame != 5);
    if let Points::InverseDepth { host, .. } = &scene.start.points {
        let host = host.clone();
        scene.start.edges.retain(|e| host[e.point] != 5);
    }
    let sol = ba::solve(&scene.start, &Options::default()).unwrap();
    assert!(sol.poses.iter().all(|p| p.t.iter().all(|v| v.is_finite())));
    assert_eq!(sol.poses[5], scene.start.poses[5]);

    // No edges at all.
    let mut empty = scene.start.clone();
    empty.edges.clear();
    let sol = ba::solve(&empty, &Options::default()).unwrap();
    assert_eq!(sol.status, Status::Degenerate);

    // Every point behind the cameras: all edges masked.
    let mut behind = scene.start.clone();
    if let Points::InverseDepth { inverse_depth, .. } = &mut behind.points {
        inverse_depth.iter_mut().for_each(|z| *z = -*z);
    }
    let sol = ba::solve(&behind, &Options::default()).unwrap();
    assert_eq!(sol.status, Status::Degenerate);
    assert!(sol.residuals.iter().all(|r| r.x.is_finite() && r.y.is_finite()));
}

#[test]
fn invalid_problems_are_rejected() {
    let scene = window(4, 5, 1, 0.0, 0.0, 7);
    let mut p = scene.start.clone();
    p.n_fixed = 5;
    assert!(ba::solve(&p, &Options::default()).unwrap_err().to_string().contains("n_fixed"));
    let mut p = scene.start.clone();
    p.edges[0].frame = 9;
    assert!(ba::solve(&p, &Options::default()).unwrap_err().to_string().contains("edge_frames"));
    let mut p = scene.start.clone();
    p.edges[0].weight.x = 0.0;
    assert!(ba::solve(&p, &Options::default()).unwrap_err().to_string().contains("weights"));
    let mut p = scene.start.clone();
    p.edges[1].target.y = f64::NAN;
    assert!(ba::solve(&p, &Options::default()).unwrap_err().to_string().contains("targets"));
    let mut p = scene.start.clone();
    p.intrinsics[2].fx = -1.0;
    assert!(ba::solve(&p, &Options::default()).unwrap_err().to_string().contains("intrinsics"));
}

#[test]
fn parallel_and_serial_passes_agree_bitwise() {
    // Both problems are above `schur::PARALLEL_MIN_EDGES`, so 3 threads take the parallel
    // path and 1 thread the serial one; the chunking (and so every sum) is the same.
    let (_, window22) = synthetic::window(22, 96, 2, 1.0, 0.0, 9);
    let (_, global_start) = global(100, 6000, 10);
    for (problem, solver) in [(&window22, LinearSolver::Dense), (&global_start, LinearSolver::Sparse)] {
        assert!(problem.edges.len() >= ba::schur::PARALLEL_MIN_EDGES);
        let opts = Options { linear_solver: solver, max_iterations: 4, ..Default::default() };
        let run = |threads| {
            rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(|| ba::solve(problem, &opts).unwrap())
        };
        let (a, b) = (run(1), run(3));
        assert_eq!(a.iterations, b.iterations);
        assert_eq!(a.chord_steps, b.chord_steps);
        assert_eq!(a.final_cost.to_bits(), b.final_cost.to_bits());
        for (p, q) in a.poses.iter().zip(&b.poses) {
            assert_eq!(p.t, q.t);
            assert_eq!(p.matrix(), q.matrix());
        }
        assert_eq!(a.residuals, b.residuals);
    }
}

#[test]
fn nielsen_damping_converges_to_the_same_cost() {
    let scene = window(10, 40, 2, 1.0, 0.0, 2);
    let opts = Options::default();
    let m = ba::solve_with(&scene.start, &opts, ba::Damping::Marquardt).unwrap();
    let n = ba::solve_with(&scene.start, &opts, ba::Damping::Nielsen).unwrap();
    assert_eq!(n.status, Status::Converged);
    assert!((m.final_cost - n.final_cost).abs() <= 1e-8 * m.final_cost, "{} vs {}", m.final_cost, n.final_cost);
}

#[test]
fn pooled_buffers_do_not_change_results() {
    // The solver reuses buffers between solves (`ba::workspace`): a solve right after solves of
    // other sizes, sparsity patterns and point models must give bit for bit what it gives
    // right after itself.
    let (_, small) = synthetic::window(6, 40, 1, 1.0, 0.1, 21);
    let (_, large) = synthetic::window(12, 96, 2, 1.0, 0.0, 22);
    let small_world = synthetic::to_world(&small);
    let large_world = synthetic::to_world(&large);
    // Sparse visibility solved densely: Ẽ has entries that must stay zero.
    let (_, sparse_a) = global(12, 400, 23);
    let (_, sparse_b) = global(13, 380, 24);
    let opts = Options { max_iterations: 6, linear_solver: LinearSolver::Dense, ..Default::default() };
    let solve = |p: &Problem| ba::solve(p, &opts).unwrap();
    for p in [&small, &small_world, &sparse_a] {
        solve(p);
        let reference = solve(p);
        for other in [&large, &large_world, &small_world, &sparse_b, &small] {
            solve(other);
            let b = solve(p);
            assert_eq!(reference.iterations, b.iterations);
            assert_eq!(reference.final_cost.to_bits(), b.final_cost.to_bits());
            assert_eq!(reference.residuals, b.residuals);
            for (x, y) in reference.poses.iter().zip(&b.poses) {
                assert_eq!(x.matrix(), y.matrix());
            }
            match (&reference.points, &b.points) {
                (Points::World(x), Points::World(y)) => assert_eq!(x, y),
                (Points::InverseDepth { inverse_depth: x, .. }, Points::InverseDepth { inverse_depth: y, .. }) => {
                    assert_eq!(x, y)
                }
                _ => panic!("point model changed"),
            }
        }
    }
}

#[test]
fn depth_priors_pin_inverse_depths_and_weight_zero_changes_nothing() {
    use mambavo_core::ba::DepthPrior;
    let (gt, start) = synthetic::window(8, 60, 2, 1.0, 0.0, 31);
    let truth = depths(&gt.points);
    let opts = Options { max_iterations: 30, ..Default::default() };
    let free = ba::solve(&start, &opts).unwrap();
    // Weight 0 everywhere: bit for bit the solve without priors.
    let mut zero = start.clone();
    zero.depth_prior = truth.iter().map(|&z| DepthPrior { inverse_depth: z, weight: 0.0 }).collect();
    let same = ba::solve(&zero, &opts).unwrap();
    assert_eq!(free.final_cost.to_bits(), same.final_cost.to_bits());
    assert_eq!(depths(&free.points), depths(&same.points));
    // Strong priors at the true inverse depths: the solution keeps them and the poses are
    // at least as good as without.
    let mut pinned = start.clone();
    pinned.depth_prior = truth.iter().map(|&z| DepthPrior { inverse_depth: z, weight: 1e10 }).collect();
    let sol = ba::solve(&pinned, &opts).unwrap();
    let worst = depths(&sol.points).iter().zip(&truth).map(|(a, b)| ((a - b) / b).abs()).fold(0.0, f64::max);
    assert!(worst < 1e-4, "prior not kept: {worst}");
    let free_err = depths(&free.points).iter().zip(&truth).map(|(a, b)| ((a - b) / b).abs()).fold(0.0, f64::max);
    assert!(free_err > 10.0 * worst);
    let (_, t_free) = pose_errors(&free.poses, &gt.poses);
    let (_, t_pinned) = pose_errors(&sol.poses, &gt.poses);
    assert!(t_pinned <= t_free * 1.05, "pinned {t_pinned} vs free {t_free}");
    // The prior is part of the cost: ½ w (ρ − ρ₀)² at the start.
    let mut one = start.clone();
    let mut prior: Vec<DepthPrior> = truth.iter().map(|&z| DepthPrior { inverse_depth: z, weight: 0.0 }).collect();
    prior[0] = DepthPrior { inverse_depth: truth[0], weight: 4.0 };
    one.depth_prior = prior;
    let zero_it = Options { max_iterations: 0, ..Default::default() };
    let c0 = ba::solve(&start, &zero_it).unwrap().initial_cost;
    let c1 = ba::solve(&one, &zero_it).unwrap().initial_cost;
    let rho = depths(&start.points)[0];
    assert!((c1 - c0 - 0.5 * 4.0 * (rho - truth[0]).powi(2)).abs() < 1e-9 * c0.max(1.0));
}

#[test]
fn invalid_depth_priors_are_rejected() {
    use mambavo_core::ba::DepthPrior;
    let (_, start) = synthetic::window(4, 10, 1, 0.0, 0.0, 32);
    let m = start.points.len();
    let opts = Options::default();
    let with = |prior: Vec<DepthPrior>| {
        let mut p = start.clone();
        p.depth_prior = prior;
        ba::solve(&p, &opts)
    };
    let ok = DepthPrior { inverse_depth: 0.5, weight: 1.0 };
    assert!(with(vec![ok; m - 1]).is_err());
    assert!(with(vec![DepthPrior { weight: -1.0, ..ok }; m]).is_err());
    assert!(with(vec![DepthPrior { weight: f64::NAN, ..ok }; m]).is_err());
    assert!(with(vec![DepthPrior { inverse_depth: f64::NAN, ..ok }; m]).is_err());
    assert!(with(vec![DepthPrior { inverse_depth: f64::NAN, weight: 0.0 }; m]).is_ok());
    let mut world = synthetic::to_world(&start);
    world.depth_prior = vec![ok; world.points.len()];
    assert!(ba::solve(&world, &opts).is_err());
}

#[test]
fn chord_steps_reach_the_same_optimum_as_full_steps() {
    // Near convergence the chord steps (frozen reduced system, fresh gradient) must land
    // where full Gauss–Newton steps do, in about as many iterations; with 1 px noise, and
    // with 10 % outliers under Huber.
    let mut total_chord_steps = 0;
    for (seed, outliers) in [(1, 0.0), (2, 0.0), (5, 0.1), (6, 0.1)] {
        let mut scene = window(10, 96, 2, 1.0, outliers, seed);
        if outliers > 0.0 {
            for e in &mut scene.start.edges {
                e.huber = 2.0;
            }
        }
        for problem in [scene.start.clone(), synthetic::to_world(&scene.start)] {
            let opts = Options { max_iterations: 100, ..Default::default() };
            let chord = ba::solve(&problem, &opts).unwrap();
            let full = ba::solve(&problem, &Options { chord_threshold: 0.0, ..opts }).unwrap();
            assert_eq!(full.chord_steps, 0);
            total_chord_steps += chord.chord_steps;
            assert_eq!((chord.status, full.status), (Status::Converged, Status::Converged));
            let rel = (chord.final_cost - full.final_cost).abs() / full.final_cost;
            assert!(rel <= 1e-10, "seed {seed}: cost {} vs {}", chord.final_cost, full.final_cost);
            let (rot, trans) = pose_errors(&chord.poses, &full.poses);
            assert!(rot <= 1e-6 && trans <= 1e-6, "seed {seed}: rot {rot} trans {trans}");
            assert_eq!(chord.active, full.active);
            let bound = full.iterations + full.iterations / 5 + 1;
            assert!(chord.iterations <= bound, "seed {seed}: {} vs {} iterations", chord.iterations, full.iterations);
        }
    }
    assert!(total_chord_steps >= 8, "{total_chord_steps} chord steps in 8 solves");
}

#[test]
fn chord_steps_stay_off_under_heavy_damping() {
    // World points, seed 3: a point crosses the minimum depth of a camera on the way, steps
    // keep blowing the cost up and λ climbs to 1e10. Small predicted decreases there mean
    // short steps, not convergence: chord steps entered on them ended in `NoProgress`
    // (measured), so they must stay off and the solve must be the full-step one exactly.
    let scene = window(10, 96, 2, 1.0, 0.0, 3);
    let problem = synthetic::to_world(&scene.start);
    let opts = Options { max_iterations: 100, ..Default::default() };
    let chord = ba::solve(&problem, &opts).unwrap();
    let full = ba::solve(&problem, &Options { chord_threshold: 0.0, ..opts }).unwrap();
    assert_eq!(chord.chord_steps, 0);
    assert_eq!((chord.status, chord.iterations), (full.status, full.iterations));
    assert_eq!(chord.final_cost, full.final_cost);
}
