//! The vocabulary tree, BoW vectors, the inverted file, training and the `.bin` format.

use mambavo_core::bow::{self, BowVector, Database, Descriptor, TrainOptions, Vocabulary, HEADER_BYTES};
use std::ops::Range;

/// Small deterministic generator (xorshift64*), so the tests need no extra crate.
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545F4914F6CDD1D)
    }
}

/// `images` images of `per_image` descriptors drawn around `places` random centres with a
/// few flipped bits each (images of the same place share centres).
fn data(images: usize, per_image: usize, seed: u64) -> (Vec<Descriptor>, Vec<Range<usize>>) {
    let mut rng = Rng::new(seed);
    let centres: Vec<Descriptor> = (0..200).map(|_| [rng.next(), rng.next(), rng.next(), rng.next()]).collect();
    let mut d = Vec::new();
    let mut ranges = Vec::new();
    for i in 0..images {
        let start = d.len();
        for _ in 0..per_image {
            let mut x = centres[(rng.next() % 50) as usize + 50 * (i % 4)];
            for _ in 0..(rng.next() % 12) {
                let b = rng.next() % 256;
                x[(b / 64) as usize] ^= 1u64 << (b % 64);
            }
            d.push(x);
        }
        ranges.push(start..d.len());
    }
    (d, ranges)
}

fn opts(k: usize, levels: usize, seed: u64) -> TrainOptions {
    TrainOptions { k, levels, seed, iterations: 10 }
}

fn trained() -> (Vocabulary, Vec<Descriptor>, Vec<Range<usize>>) {
    let (d, r) = data(12, 300, 1);
    let v = bow::train(&d, &r, &opts(6, 3, 7), "{\"note\": \"test\"}".into()).unwrap();
    (v, d, r)
}

#[test]
fn training_is_well_formed_and_deterministic_for_any_thread_count() {
    let (d, r) = data(16, 2500, 3); // 40,000 descriptors: the root takes the parallel path
    let o = opts(8, 3, 11);
    let pools: Vec<_> = [1, 2, 4].iter().map(|&n| rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap()).collect();
    let vocs: Vec<Vocabulary> = pools.iter().map(|p| p.install(|| bow::train(&d, &r, &o, String::new()).unwrap())).collect();
    assert!(vocs.iter().all(|v| *v == vocs[0]));
    assert!(vocs.iter().all(|v| v.to_bytes() == vocs[0].to_bytes()));
    let other = bow::train(&d, &r, &opts(8, 3, 12), String::new()).unwrap();
    assert_ne!(other.centroids(), vocs[0].centroids());
    let v = &vocs[0];
    assert!(v.num_words() > 50 && v.num_words() <= 512);
    // IDF is ln(N / n_i) ≥ 0, at most ln N.
    assert!(v.idf().iter().all(|&x| (0.0..=(16f64).ln() + 1e-12).contains(&x)));
    for w in v.words(&d) {
        assert!((w as usize) < v.num_words());
    }
    // The table form round-trips.
    let back = Vocabulary::from_table(
        v.k(),
        v.levels(),
        v.centroids().to_vec(),
        &v.children_table(),
        v.node_word(),
        v.idf().to_vec(),
        String::new(),
    )
    .unwrap();
    assert_eq!(&back, v);
}

#[test]
fn transform_and_score() {
    let (v, d, r) = trained();
    let bows: Vec<BowVector> = r.iter().map(|x| v.transform(&d[x.clone()])).collect();
    for b in &bows {
        assert!((b.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(b.words.windows(2).all(|w| w[0] < w[1]) && b.weights.iter().all(|&x| x > 0.0));
        assert!((bow::score(b, b) - 1.0).abs() < 1e-12);
    }
    let dense = |b: &BowVector| {
        let mut x = vec![0.0; v.num_words()];
        for (&w, &y) in b.words.iter().zip(&b.weights) {
            x[w as usize] = y;
        }
        x
    };
    for a in &bows {
        for b in &bows {
            let l1: f64 = dense(a).iter().zip(dense(b)).map(|(x, y)| (x - y).abs()).sum();
            assert!((bow::score(a, b) - (1.0 - 0.5 * l1)).abs() < 1e-12);
            assert_eq!(bow::score(a, b), bow::score(b, a));
        }
    }
    // Images of the same place (i, i + 4) are more alike than of different places.
    assert!(bow::score(&bows[0], &bows[4]) > bow::score(&bows[0], &bows[1]));
    assert!(v.transform(&[]).is_empty());
}

#[test]
fn database_matches_brute_force_with_filters_and_top_n() {
    let (v, d, r) = trained();
    let bows: Vec<BowVector> = r.iter().map(|x| v.transform(&d[x.clone()])).collect();
    let mut db = Database::new(v.num_words());
    for (i, b) in bows.iter().enumerate() {
        db.add(10 * i as i64, i as f64, b.clone()).unwrap();
    }
    let q = &bows[5];
    let s = db.scores(q);
    for (i, b) in bows.iter().enumerate() {
        assert!((s[i] - bow::score(q, b)).abs() < 1e-12);
    }
    let all = db.query(q, None, 0.0, |_, _| true);
    assert_eq!(all[0].key, 50);
    assert!(all.windows(2).all(|w| w[0].score >= w[1].score));
    let top = db.query(q, Some(3), 0.0, |_, _| true);
    assert_eq!(top, all[..3].to_vec());
    let gap = db.query(q, None, 0.0, |key, _| key <= 50 - 30);
    assert!(!gap.is_empty() && gap.iter().all(|h| h.key <= 20));
    let strict = db.query(q, None, 0.5, |_, _| true);
    assert!(strict.iter().all(|h| h.score >= 0.5));
    assert!(db.add(0, 0.0, q.clone()).is_err()); // duplicate key
    assert!(db.add(1000, 0.0, BowVector { words: vec![v.num_words() as u32], weights: vec![1.0] }).is_err());
}

#[test]
fn binary_round_trip_gives_identical_scores() {
    let (v, d, r) = trained();
    let bytes = v.to_bytes();
    let back = Vocabulary::from_bytes(&bytes, "mem").unwrap();
    assert_eq!(back, v);
    assert_eq!(back.info(), "{\"note\": \"test\"}");
    for x in &r {
        assert_eq!(back.transform(&d[x.clone()]), v.transform(&d[x.clone()]));
    }
    let dir = std::env::temp_dir().join(format!("mambavo-bow-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("v.bin");
    v.save(&path).unwrap();
    assert_eq!(Vocabulary::load(&path).unwrap(), v);
    let err = Vocabulary::load(&dir.join("missing.bin")).unwrap_err().to_string();
    assert!(err.contains("missing.bin"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn corrupt_truncated_and_foreign_bytes_are_errors() {
    let (v, _, _) = trained();
    let good = v.to_bytes();
    let check = |b: &[u8], what: &str| {
        let e = Vocabulary::from_bytes(b, "'f.bin'").unwrap_err().to_string();
        assert!(e.contains("f.bin") && e.contains(what), "{e}");
    };
    check(&[], "truncated");
    check(&good[..HEADER_BYTES - 1], "truncated");
    check(&good[..good.len() - 1], "truncated");
    check(&good[..good.len() / 2], "truncated");
    check(b"PK\x03\x04 this is a zip file, not a vocabulary at all........", "magic");
    let mut extra = good.clone();
    extra.push(0);
    check(&extra, "trailing");
    let mut flipped = good.clone();
    flipped[HEADER_BYTES + 100] ^= 0x10;
    check(&flipped, "checksum");
    let mut version = good.clone();
    version[8] = 9;
    check(&version, "version");
    // A consistent checksum over a broken tree: a child count above k.
    let mut tree = good.clone();
    let n = v.num_nodes();
    tree[HEADER_BYTES + 32 * n] = 200;
    let sum = bow::fnv1a64(&tree[HEADER_BYTES..]);
    tree[32..40].copy_from_slice(&sum.to_le_bytes());
    check(&tree, "tree");
    // Huge sizes in the header do not allocate or overflow.
    let mut huge = good.clone();
    huge[20..24].copy_from_slice(&u32::MAX.to_le_bytes());
    check(&huge, "truncated");
}

#[test]
fn bad_training_input() {
    let (d, r) = data(2, 50, 5);
    assert!(bow::train(&d, &r[..1], &opts(4, 2, 0), String::new()).is_err());
    let same = vec![d[0]; 20];
    let e = bow::train(&same, &[0..10, 10..20], &opts(4, 2, 0), String::new()).unwrap_err();
    assert!(e.to_string().contains("distinct"));
    assert!(bow::train(&d, &r, &opts(1, 2, 0), String::new()).is_err());
    assert!(bow::train(&d, &r, &opts(4, 0, 0), String::new()).is_err());
    assert!(bow::train(&d, &[0..d.len() + 1, 0..1], &opts(4, 2, 0), String::new()).is_err());
}
