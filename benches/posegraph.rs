//! Pose-graph optimisation: a synthetic helix (always) and the g2o benchmarks sphere2500,
//! parking-garage and torus3D when `../shared/data/solvers/g2o/` is present (or the folder
//! named by `MAMBAVO_G2O_DIR`). Single thread. The side-by-side comparison with GTSAM and g2o
//! is `benches/compare_posegraph.py`.

use criterion::{criterion_group, criterion_main, Criterion};
use mambavo_core::posegraph::synthetic::{helix, noisy_graph};
use mambavo_core::posegraph::{self, g2o, InformationPolicy, Initialization, Options};
use std::hint::black_box;
use std::path::PathBuf;

fn data_dir() -> PathBuf {
    std::env::var_os("MAMBAVO_G2O_DIR").map(PathBuf::from).unwrap_or_else(|| {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/solvers/g2o")
    })
}

fn bench_posegraph(c: &mut Criterion) {
    let truth = helix(100, 5, 10.0, 2.0);
    let graph = noisy_graph(&truth, 100, 0.02, 0.005, 1);
    let opts = Options::default();
    let mut group = c.benchmark_group("posegraph");
    group.sample_size(10);
    group.bench_function("helix500_solve", |b| b.iter(|| posegraph::optimize(black_box(&graph), &opts).unwrap()));

    let chordal = Options { initialization: Initialization::Chordal, ..Default::default() };
    for (name, runs) in [
        ("parking-garage", &[("given", false), ("chordal", true)][..]),
        ("sphere2500", &[("given", false), ("chordal", true)][..]),
        ("torus3D", &[("chordal", true)][..]),
    ] {
        let path = data_dir().join(format!("{name}.g2o"));
        let Some(path) = path.to_str().filter(|_| path.is_file()) else {
            eprintln!("skipping {name}: {} not found", path.display());
            continue;
        };
        let graph = g2o::read_g2o(path, InformationPolicy::Reject).unwrap().to_se3_graph().unwrap();
        for &(label, use_chordal) in runs {
            let o = if use_chordal { &chordal } else { &opts };
            group.bench_function(format!("{name}_{label}"), |b| {
                b.iter(|| posegraph::optimize(black_box(&graph), o).unwrap())
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_posegraph);
criterion_main!(benches);
