//! Place recognition: BoW transform, L1 score, inverted-file query and vocabulary training.
//! The transform and the query use the shipped vocabulary (k = 8, L = 5, 32,692 words);
//! descriptors are synthetic (random centres with a few flipped bits), fixed seeds. The
//! numpy side by side is benches/bench_loop.py (`--bow`).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use mambavo_core::bow::{self, BowVector, Database, Descriptor, TrainOptions, Vocabulary};
use std::hint::black_box;
use std::path::Path;

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545F4914F6CDD1D)
    }
}

/// `images` images of `per_image` descriptors around 2,000 random centres.
fn images(rng: &mut Rng, images: usize, per_image: usize) -> Vec<Vec<Descriptor>> {
    let centres: Vec<Descriptor> = (0..2000).map(|_| [rng.next(), rng.next(), rng.next(), rng.next()]).collect();
    (0..images)
        .map(|_| {
            (0..per_image)
                .map(|_| {
                    let mut x = centres[(rng.next() % 2000) as usize];
                    for _ in 0..(rng.next() % 16) {
                        let b = rng.next() % 256;
                        x[(b / 64) as usize] ^= 1u64 << (b % 64);
                    }
                    x
                })
                .collect()
        })
        .collect()
}

fn shipped() -> Vocabulary {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/mambavo/loop/data/orb_vocabulary_k8_l5.bin");
    Vocabulary::load(&path).expect("the shipped vocabulary (python/mambavo/loop/data)")
}

fn bench(c: &mut Criterion) {
    let voc = shipped();
    let mut rng = Rng(0x1234_5678_9abc_def1);
    let imgs = images(&mut rng, 2000, 1000);
    let mut g = c.benchmark_group("bow");
    g.bench_function("transform_1000_k8_l5", |b| b.iter(|| voc.transform(black_box(&imgs[0]))));
    let bows: Vec<BowVector> = imgs.iter().map(|d| voc.transform(d)).collect();
    g.bench_function("score", |b| b.iter(|| bow::score(black_box(&bows[0]), black_box(&bows[1]))));
    for n in [60usize, 2000] {
        let mut db = Database::new(voc.num_words());
        for (i, v) in bows.iter().take(n).enumerate() {
            db.add(i as i64, i as f64, v.clone()).unwrap();
        }
        let q = &bows[n / 2];
        let gap = n as i64 / 2 - 15;
        g.bench_with_input(BenchmarkId::new("query_top5", n), &n, |b, _| {
            b.iter(|| db.query(black_box(q), Some(5), 0.01, |key, _| key <= gap))
        });
    }
    g.sample_size(10);
    let train_imgs = &imgs[..100]; // 100,000 descriptors
    let flat: Vec<Descriptor> = train_imgs.iter().flatten().copied().collect();
    let ranges: Vec<_> = (0..train_imgs.len()).map(|i| i * 1000..(i + 1) * 1000).collect();
    let o = TrainOptions { k: 8, levels: 4, seed: 0, iterations: 10 };
    for threads in [1usize, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        g.bench_with_input(BenchmarkId::new("train_100k_k8_l4_threads", threads), &threads, |b, _| {
            b.iter(|| pool.install(|| bow::train(black_box(&flat), &ranges, &o, String::new()).unwrap()))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
