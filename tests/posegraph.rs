//! Pose-graph optimisation: analytic Jacobians, recovery of noisy loops, robust rejection of
//! false loops, Sim(3) scale-drift correction, the gauge, the g2o reader / writer and the
//! information-matrix policy.

use mambavo_core::ba::synthetic::Rng;
use mambavo_core::lie::{Sim3, Vector7, SE3};
use mambavo_core::posegraph::g2o::{self, G2oGraph};
use mambavo_core::posegraph::synthetic::{diagonal_information, helix, noisy_graph, scale_drift_loop};
use mambavo_core::posegraph::{
    self, edge_error, edge_jacobians, information, retract, Edge, InformationPolicy, Initialization,
    LinearSolver, Options, PoseGraph, PoseGroup, Robust, Se3Graph, Status,
};
use nalgebra::{Matrix6, SVector, Vector3};

fn random_se3(rng: &mut Rng, t: f64, r: f64) -> SE3 {
    SE3::exp(&rng.v6(t, r))
}

fn random_sim3(rng: &mut Rng, t: f64, r: f64, s: f64) -> Sim3 {
    let x = rng.v6(t, r);
    let mut z = Vector7::zeros();
    z.fixed_rows_mut::<6>(0).copy_from(&x);
    z[6] = s * rng.normal();
    Sim3::exp(&z)
}

/// Largest difference between the analytic Jacobians and central differences of the error
/// under right perturbations.
fn jacobian_error<G: PoseGroup<D>, const D: usize>(z: G, ti: G, tj: G) -> f64 {
    let zi = z.inverse();
    let (_, ji, jj) = edge_jacobians(&zi, &ti, &tj).unwrap();
    let h = 1e-6;
    let mut worst: f64 = 0.0;
    for k in 0..D {
        let mut d = SVector::<f64, D>::zeros();
        d[k] = h;
        let num_i = (edge_error(&zi, &retract(&ti, &d), &tj) - edge_error(&zi, &retract(&ti, &-d), &tj)) / (2.0 * h);
        let num_j = (edge_error(&zi, &ti, &retract(&tj, &d)) - edge_error(&zi, &ti, &retract(&tj, &-d))) / (2.0 * h);
        worst = worst.max((num_i - ji.column(k)).amax()).max((num_j - jj.column(k)).amax());
    }
    worst
}

#[test]
fn jacobians_match_finite_differences() {
    let mut rng = Rng(7);
    for (k, scale) in [0.01, 0.3, 1.0, 1.6].into_iter().enumerate() {
        for _ in 0..5 {
            let (ti, tj) = (random_se3(&mut rng, 3.0, 1.0), random_se3(&mut rng, 3.0, 1.0));
            // Measurements near, and (for the larger scales) far from, the true relative pose.
            let z = ti.inverse().compose(&tj).compose(&random_se3(&mut rng, scale, scale));
            let err = jacobian_error(z, ti, tj);
            assert!(err < 1e-6, "SE(3) case {k}: {err}");
            let (si, sj) = (random_sim3(&mut rng, 3.0, 1.0, 0.5), random_sim3(&mut rng, 3.0, 1.0, 0.5));
            let zs = si.inverse().compose(&sj).compose(&random_sim3(&mut rng, scale, scale, 0.3 * scale));
            let err = jacobian_error(zs, si, sj);
            assert!(err < 1e-6, "Sim(3) case {k}: {err}");
        }
    }
}

fn max_pose_error(a: &[SE3], b: &[SE3]) -> (f64, f64) {
    let mut t: f64 = 0.0;
    let mut r: f64 = 0.0;
    for (x, y) in a.iter().zip(b) {
        let d = x.inverse().compose(y).log();
        t = t.max(Vector3::new(d[0], d[1], d[2]).norm());
        r = r.max(Vector3::new(d[3], d[4], d[5]).norm());
    }
    (t, r)
}

fn scene(seed: u64) -> (Vec<SE3>, Se3Graph) {
    let truth = helix(40, 2, 5.0, 1.0);
    let graph = noisy_graph(&truth, 40, 0.02, 0.005, seed);
    (truth, graph)
}

#[test]
fn noisy_loop_is_recovered() {
    let (truth, graph) = scene(1);
    let (t0, _) = max_pose_error(&graph.poses, &truth);
    let sol = posegraph::optimize(&graph, &Options::default()).unwrap();
    assert_eq!(sol.status, Status::Converged, "{:?}", sol.status);
    let (t1, r1) = max_pose_error(&sol.poses, &truth);
    assert!(t0 > 0.2, "the odometry start should have drifted ({t0})");
    assert!(t1 < t0 / 4.0 && t1 < 0.2 && r1 < 0.03, "trans {t1} rot {r1} (start {t0})");
    // The minimum is below the cost at the truth, and the truth's cost is about ½·6·E.
    let at_truth = posegraph::evaluate(&truth, &graph.edges, Robust::None).0;
    assert!(sol.final_cost <= at_truth, "{} vs {at_truth}", sol.final_cost);
    let expected = 3.0 * graph.edges.len() as f64;
    assert!((at_truth - expected).abs() < 0.25 * expected, "{at_truth} vs {expected}");
    // The gauge vertex did not move.
    assert_eq!(sol.poses[0], graph.poses[0]);
    // Converged: the gradient of the final state is tiny, the cost as evaluated.
    let (c, chi2) = posegraph::evaluate(&sol.poses, &graph.edges, Robust::None);
    assert!((c - sol.final_cost).abs() <= 1e-12 * c);
    assert_eq!(chi2.len(), graph.edges.len());
}

#[test]
fn dense_and_sparse_agree_and_runs_are_deterministic() {
    let (_, graph) = scene(2);
    let dense = Options { linear_solver: LinearSolver::Dense, ..Default::default() };
    let sparse = Options { linear_solver: LinearSolver::Sparse, ..Default::default() };
    let a = posegraph::optimize(&graph, &dense).unwrap();
    let b = posegraph::optimize(&graph, &sparse).unwrap();
    assert!((a.final_cost - b.final_cost).abs() < 1e-9 * a.final_cost);
    let (t, r) = max_pose_error(&a.poses, &b.poses);
    assert!(t < 1e-7 && r < 1e-7, "{t} {r}");
    let c = posegraph::optimize(&graph, &sparse).unwrap();
    assert_eq!(b.poses, c.poses);
    assert_eq!(b.final_cost.to_bits(), c.final_cost.to_bits());
}

#[test]
fn several_fixed_vertices_stay_fixed() {
    let (truth, mut graph) = scene(3);
    graph.fixed = vec![0, 17, 55];
    for &f in &graph.fixed {
        graph.poses[f] = truth[f];
    }
    let sol = posegraph::optimize(&graph, &Options::default()).unwrap();
    for &f in &graph.fixed {
        assert_eq!(sol.poses[f], truth[f]);
    }
    assert!(sol.final_cost < sol.initial_cost);
}

fn with_false_loop(graph: &Se3Graph, truth: &[SE3]) -> (Se3Graph, usize) {
    // Claims that vertex 10 and vertex 30 (opposite sides of the circle, 10 m apart) coincide.
    let mut g = graph.clone();
    let info = graph.edges[0].information;
    g.edges.push(Edge { i: 10, j: 30, measurement: SE3::identity(), information: info });
    let _ = truth;
    let k = g.edges.len() - 1;
    (g, k)
}

#[test]
fn robust_kernels_reject_a_false_loop() {
    let (truth, graph) = scene(4);
    let (bad, k) = with_false_loop(&graph, &truth);
    let clean = posegraph::optimize(&graph, &Options::default()).unwrap();
    let (t_clean, _) = max_pose_error(&clean.poses, &truth);

    let plain = posegraph::optimize(&bad, &Options::default()).unwrap();
    let (t_plain, _) = max_pose_error(&plain.poses, &truth);
    assert!(t_plain > 1.0, "least squares should be dragged by the false loop ({t_plain})");

    let threshold = 12.591587243743977f64.sqrt();
    for robust in [Robust::Cauchy(threshold), Robust::Huber(threshold)] {
        let sol = posegraph::optimize(&bad, &Options { robust, ..Default::default() }).unwrap();
        let (t, r) = max_pose_error(&sol.poses, &truth);
        assert!(sol.outlier[k], "{robust:?}: the false loop is not flagged");
        let flagged = sol.outlier.iter().filter(|&&o| o).count();
        match robust {
            Robust::Cauchy(_) => {
                // The false loop is switched off: the result matches the clean graph's.
                assert!(t < t_clean + 0.02 && r < 0.05, "Cauchy: trans {t} rot {r} (clean {t_clean})");
                assert!(sol.robust_weight[k] < 1e-4, "weight {}", sol.robust_weight[k]);
                assert_eq!(flagged, 1, "only the false loop is an outlier");
            }
            _ => {
                // Huber bounds the false loop's pull (linear, not quadratic).
                assert!(t < 0.2 * t_plain, "Huber: trans {t} vs plain {t_plain}");
            }
        }
    }
}

#[test]
fn sim3_graph_corrects_scale_drift() {
    let (truth, graph) = scale_drift_loop(60, 10.0, 0.01);
    let pos_err = |poses: &[Sim3]| -> f64 {
        poses.iter().zip(&truth).map(|(p, t)| (p.t - t).norm()).fold(0.0, f64::max)
    };
    let before = pos_err(&graph.poses);
    let sol = posegraph::optimize(&graph, &Options::default()).unwrap();
    let after = pos_err(&sol.poses);
    assert!(before > 5.0, "the drifting odometry should be far off ({before})");
    assert!(after < before / 10.0, "Sim(3): {after} vs start {before}");
    // The recovered scales follow the drift: the last keyframe's map is ≈ 1.01^59 too large.
    let s_last = sol.poses[59].s;
    let expected = 1.0 / 1.01f64.powi(59);
    assert!((s_last / expected - 1.0).abs() < 0.1, "{s_last} vs {expected}");

    // An SE(3) graph on the same odometry cannot absorb the scale error.
    let se3 = PoseGraph {
        poses: graph.poses.iter().map(|p| SE3 { rot: p.rot, t: p.t }).collect(),
        edges: graph
            .edges
            .iter()
            .map(|e| Edge {
                i: e.i,
                j: e.j,
                measurement: SE3 { rot: e.measurement.rot, t: e.measurement.t },
                information: e.information.fixed_view::<6, 6>(0, 0).into_owned(),
            })
            .collect(),
        fixed: vec![0],
    };
    // The chordal start (rotations, then translations at the given scales) reaches the same
    // minimum.
    let chordal = posegraph::optimize(&graph, &Options { initialization: Initialization::Chordal, ..Default::default() }).unwrap();
    assert!((chordal.final_cost - sol.final_cost).abs() < 1e-6 * sol.final_cost, "{} vs {}", chordal.final_cost, sol.final_cost);
    let rigid = posegraph::optimize(&se3, &Options::default()).unwrap();
    let rigid_err = rigid.poses.iter().zip(&truth).map(|(p, t)| (p.t - t).norm()).fold(0.0, f64::max);
    assert!(after < rigid_err / 3.0, "Sim(3) {after} vs SE(3) {rigid_err}");
}

#[test]
fn chordal_initialisation_recovers_from_a_bad_start() {
    let (truth, mut graph) = scene(5);
    let mut rng = Rng(99);
    for p in graph.poses.iter_mut().skip(1) {
        *p = p.compose(&SE3::exp(&rng.v6(2.0, 1.5)));
    }
    let (t0, r0) = max_pose_error(&graph.poses, &truth);
    let reference = posegraph::optimize(&scene(5).1, &Options::default()).unwrap();
    let opts = Options { initialization: Initialization::Chordal, ..Default::default() };
    let sol = posegraph::optimize(&graph, &opts).unwrap();
    assert_eq!(sol.status, Status::Converged);
    // The same minimum as from the odometry start.
    assert!((sol.final_cost - reference.final_cost).abs() < 1e-9 * reference.final_cost);
    let (t, r) = max_pose_error(&sol.poses, &reference.poses);
    assert!(t < 1e-6 && r < 1e-6, "trans {t} rot {r} (start {t0} {r0})");
    // From the scrambled start alone, plain Levenberg–Marquardt does worse.
    let plain = posegraph::optimize(&graph, &Options::default()).unwrap();
    assert!(plain.final_cost > reference.final_cost * 1.01, "{} {}", plain.final_cost, reference.final_cost);
}

#[test]
fn invalid_graphs_are_rejected_with_the_argument_named() {
    let (_, graph) = scene(6);
    let msg = |g: &Se3Graph| posegraph::optimize(g, &Options::default()).unwrap_err().to_string();

    let mut g = graph.clone();
    g.edges[3].information[(0, 0)] = -1.0;
    let m = msg(&g);
    assert!(m.contains("information") && m.contains("edge 3") && m.contains("positive definite"), "{m}");

    let mut g = graph.clone();
    g.edges[2].information[(0, 1)] = 5.0;
    assert!(msg(&g).contains("not symmetric"), "{}", msg(&g));

    let mut g = graph.clone();
    g.edges[1].j = g.edges[1].i;
    assert!(msg(&g).contains("itself"));

    let mut g = graph.clone();
    g.edges[0].j = 1000;
    assert!(msg(&g).contains("edge 0"));

    let mut g = graph.clone();
    g.fixed.clear();
    assert!(msg(&g).contains("fixed"));

    let mut g = graph.clone();
    g.poses[4].t.x = f64::NAN;
    assert!(msg(&g).contains("vertex 4"));

    let bad = Options { robust: Robust::Cauchy(-1.0), ..Default::default() };
    assert!(posegraph::optimize(&graph, &bad).unwrap_err().to_string().contains("robust_threshold"));
}

#[test]
fn repair_rule_clamps_eigenvalues_of_defective_matrices_only() {
    let good = diagonal_information(0.1, 0.05);
    assert_eq!(information::apply(&good, InformationPolicy::Repair { floor: 1e-6 }).unwrap(), None);
    let mut bad = good;
    bad[(0, 1)] = 150.0;
    bad[(1, 0)] = 150.0; // eigenvalues 100 ± 150: one negative
    assert!(information::apply(&bad, InformationPolicy::Reject).is_err());
    let fixed = information::apply(&bad, InformationPolicy::Repair { floor: 1e-3 }).unwrap().unwrap();
    let eig = nalgebra::SymmetricEigen::new(fixed).eigenvalues;
    let lmax = eig.max();
    assert!((lmax - 400.0).abs() < 1e-9, "{lmax}");
    assert!((eig.min() - 1e-3 * lmax).abs() < 1e-9, "{}", eig.min());
    assert!(fixed.cholesky().is_some());
    // Positive eigenvalues are kept.
    assert!(eig.iter().any(|&l| (l - 250.0).abs() < 1e-9));
    let neg = -Matrix6::<f64>::identity();
    assert!(information::apply(&neg, InformationPolicy::Repair { floor: 1e-6 }).is_err());
}

fn small_g2o() -> String {
    let (_, graph) = scene(8);
    let mut g = G2oGraph::from_se3_graph(&graph);
    g.fixed = vec![0];
    g.to_text().unwrap()
}

#[test]
fn g2o_text_round_trips_exactly() {
    let text = small_g2o();
    let a = g2o::parse_g2o(&text, "test", InformationPolicy::Reject).unwrap();
    let b = g2o::parse_g2o(&a.to_text().unwrap(), "test", InformationPolicy::Reject).unwrap();
    assert_eq!(a.ids, b.ids);
    assert_eq!(a.edges, b.edges);
    assert_eq!(a.fixed, vec![0]);
    assert_eq!(a.information, b.information);
    for (x, y) in a.poses.iter().zip(&b.poses).chain(a.measurements.iter().zip(&b.measurements)) {
        assert!((x - y).abs() <= 1e-15, "{x} {y}");
    }
    let graph = a.to_se3_graph().unwrap();
    assert_eq!(graph.fixed, vec![0]);
    assert_eq!(graph.edges.len(), 80 + 40 - 1);
}

#[test]
fn corrupt_g2o_lines_name_their_line() {
    let text = small_g2o();
    let lines: Vec<&str> = text.lines().collect();
    let edit = |k: usize, new: &str| -> String {
        let mut l: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
        l[k] = new.to_string();
        l.join("\n")
    };
    let err = |t: &str| g2o::parse_g2o(t, "x.g2o", InformationPolicy::Reject).unwrap_err().to_string();
    let e_line = lines.iter().position(|l| l.starts_with("EDGE")).unwrap();
    let truncated: String = lines[e_line].rsplit_once(' ').unwrap().0.to_string();
    for (k, bad, needle) in [
        (4, "VERTEX_SE3:QUAT 4 1 2 3 0 0 0", "needs 8 fields"),
        (4, "VERTEX_SE3:QUAT 4 1 2 x 0 0 0 1", "not a number"),
        (4, "VERTEX_SE3:QUAT 4 1 2 nan 0 0 0 1", "not finite"),
        (4, "VERTEX_SE3:QUAT 4 1 2 3 0 0 0 2", "unit quaternion"),
        (4, "VERTEX_SE3:QUAT 3 1 2 3 0 0 0 1", "already defined"),
        (4, "VERTEX_XYZ 4 1 2 3", "unknown record"),
        (e_line, &truncated, "needs 30 fields"),
        (e_line, "EDGE_SE3:QUAT 0 999 0 0 0 0 0 0 1 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1", "not defined"),
        (e_line, "EDGE_SE3:QUAT 0 0 0 0 0 0 0 0 1 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1", "itself"),
        (e_line, "EDGE_SE3:QUAT 0 1 0 0 0 0 0 0 1 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 -1", "positive definite"),
        (e_line, "EDGE_SE2 0 1 0 0 0 1 0 0 1 0 1", "mixes"),
    ] {
        let m = err(&edit(k, bad));
        assert!(m.contains(&format!("x.g2o: line {}:", k + 1)) && m.contains(needle), "{bad}: {m}");
    }
    let m = g2o::read_g2o("/nonexistent/file.g2o", InformationPolicy::Reject).unwrap_err().to_string();
    assert!(m.contains("/nonexistent/file.g2o"), "{m}");
}

#[test]
fn g2o_repair_policy_reports_repaired_edges() {
    let text = small_g2o();
    let mut lines: Vec<String> = text.lines().map(|s| s.to_string()).collect();
    let edges: Vec<usize> = (0..lines.len()).filter(|&k| lines[k].starts_with("EDGE")).collect();
    // Make edges 5 and 9 indefinite: I11 = −1.
    for &e in [edges[5], edges[9]].iter() {
        let mut t: Vec<String> = lines[e].split(' ').map(|s| s.to_string()).collect();
        t[10] = "-1".into();
        lines[e] = t.join(" ");
    }
    let text = lines.join("\n");
    assert!(g2o::parse_g2o(&text, "t", InformationPolicy::Reject).is_err());
    let g = g2o::parse_g2o(&text, "t", InformationPolicy::Repair { floor: 1e-6 }).unwrap();
    assert_eq!(g.repaired, vec![5, 9]);
    let graph = g.to_se3_graph().unwrap();
    assert!(graph.validate().is_ok());
    let sol = posegraph::optimize(&graph, &Options::default()).unwrap();
    assert!(sol.final_cost.is_finite() && sol.final_cost < sol.initial_cost);
}

#[test]
fn se2_records_parse_and_write() {
    let text = "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1.5 0.25 0.1\n# comment\n\nEDGE_SE2 0 1 1.5 0.25 0.1 10 0 0 10 0 40\nFIX 0\n";
    let g = g2o::parse_g2o(text, "se2", InformationPolicy::Reject).unwrap();
    assert_eq!(g.kind, g2o::G2oKind::Se2);
    assert_eq!(g.poses, vec![0.0, 0.0, 0.0, 1.5, 0.25, 0.1]);
    assert_eq!(g.information, vec![10.0, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 40.0]);
    let again = g2o::parse_g2o(&g.to_text().unwrap(), "se2", InformationPolicy::Reject).unwrap();
    assert_eq!(g, again);
    assert!(g.to_se3_graph().is_err());
}

#[test]
fn cost_matches_a_direct_evaluation() {
    let (_, graph) = scene(9);
    let k = 100; // a loop edge (odometry edges are exact at the chained start)
    let e = &graph.edges[k];
    let r = (e.measurement.inverse().compose(&graph.poses[e.i].inverse()).compose(&graph.poses[e.j])).log();
    let s = r.dot(&(e.information * r));
    let (_, chi2) = posegraph::evaluate(&graph.poses, &graph.edges, Robust::None);
    assert!(s > 1e-3 && (chi2[k] - s).abs() <= 1e-9 * s, "{} vs {s}", chi2[k]);
    let c = 2.0f64;
    let (huber, _) = posegraph::evaluate(&graph.poses, &graph.edges, Robust::Huber(c));
    let expected: f64 = 0.5 * chi2.iter().map(|&s| if s <= c * c { s } else { 2.0 * c * s.sqrt() - c * c }).sum::<f64>();
    assert!((huber - expected).abs() <= 1e-12 * expected);
}

#[test]
fn components_without_a_fixed_vertex_and_isolated_vertices_are_handled() {
    // Two copies of a loop, only the first anchored, plus an isolated vertex.
    let (_, graph) = scene(10);
    let n = graph.poses.len();
    let mut g = graph.clone();
    g.poses.extend(graph.poses.iter().copied());
    g.poses.push(SE3::identity());
    g.edges.extend(graph.edges.iter().map(|e| Edge { i: e.i + n, j: e.j + n, ..*e }));
    let sol = posegraph::optimize(&g, &Options::default()).unwrap();
    let single = posegraph::optimize(&graph, &Options::default()).unwrap();
    assert!(sol.final_cost.is_finite());
    // Each copy reaches the single loop's minimum (the free copy up to its gauge).
    assert!((sol.final_cost - 2.0 * single.final_cost).abs() < 1e-6 * single.final_cost, "{} vs {}", sol.final_cost, single.final_cost);
    assert_eq!(sol.poses[2 * n], SE3::identity());
    let c = posegraph::cost(&g, Robust::None).unwrap();
    assert!((c - sol.initial_cost).abs() <= 1e-12 * c);
}
