//! Binary bag-of-words place recognition (DBoW2-style), the Rust half of `mambavo.loop`.
//!
//! * [`Vocabulary`]: a hierarchical vocabulary tree over 256-bit ORB descriptors. A
//!   descriptor's word is found by descending from the root to the child whose centre is
//!   nearest in Hamming distance (first one on ties), down to a leaf. Leaves are words; each
//!   has an IDF weight. Nodes are stored in breadth-first order and the children of a node
//!   are consecutive, so the tree is just one child count per node.
//! * [`Vocabulary::transform`]: the L1-normalised TF-IDF [`BowVector`] of an image;
//!   [`score`]: DBoW2's L1 score `1 − ½‖v − w‖₁ = Σᵢ min(vᵢ, wᵢ)`.
//! * [`Database`]: an inverted file (word → entries with their weights) scoring a query
//!   against every entry that shares a word, with top-N and an exclusion predicate.
//! * [`train`]: k-majority (k-medians under the Hamming distance: a centre is the bitwise
//!   majority of its members) grown level by level, k-means++ seeding from a per-node
//!   generator derived from the seed and the node id. Nodes of a level are split in
//!   parallel and large nodes are also split with parallel assignment and bit counting; all
//!   reductions are integer, so the tree is the same for any number of threads.
//! * A compact binary file format (`to_bytes` / `from_bytes`, `save` / `load`), documented
//!   in `docs/loop_closure.md`.

use crate::error::{Error, Result};
use crate::rng::SplitMix64;
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::Path;

/// Bytes in an ORB descriptor.
pub const DESCRIPTOR_BYTES: usize = 32;
/// A 256-bit descriptor as four little-endian u64 words (bytes 0–7 in word 0).
pub type Descriptor = [u64; 4];

/// Magic bytes that open a `.bin` vocabulary file.
pub const MAGIC: &[u8; 8] = b"MVOVOCAB";
/// The version of the `.bin` format this code reads and writes.
pub const FORMAT_VERSION: u32 = 1;
/// Size of the `.bin` header in bytes.
pub const HEADER_BYTES: usize = 40;
/// The largest branching factor (child counts are stored as one byte).
pub const MAX_K: usize = 255;
/// The deepest tree accepted.
pub const MAX_LEVELS: usize = 32;

/// Work items below this many descriptors are processed sequentially.
const PARALLEL_MIN: usize = 16_384;
const CHUNK: usize = 4096;

/// Hamming distance of two descriptors (popcount of the XOR). The batch loops below are
/// also compiled with the POPCNT instruction and pick that version at run time.
#[inline(always)]
pub fn hamming(a: &Descriptor, b: &Descriptor) -> u32 {
    (a[0] ^ b[0]).count_ones() + (a[1] ^ b[1]).count_ones() + (a[2] ^ b[2]).count_ones() + (a[3] ^ b[3]).count_ones()
}

/// One descriptor from 32 bytes.
#[inline]
pub fn descriptor(bytes: &[u8]) -> Descriptor {
    let mut d = [0u64; 4];
    for (w, c) in d.iter_mut().zip(bytes.chunks_exact(8)) {
        *w = u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]);
    }
    d
}

/// Descriptors from packed rows of 32 bytes.
pub fn descriptors(bytes: &[u8]) -> Result<Vec<Descriptor>> {
    if !bytes.len().is_multiple_of(DESCRIPTOR_BYTES) {
        return Err(Error::invalid("descriptors", format!("a multiple of {DESCRIPTOR_BYTES} bytes, got {}", bytes.len())));
    }
    Ok(bytes.chunks_exact(DESCRIPTOR_BYTES).map(descriptor).collect())
}

/// The 32 bytes of a descriptor.
pub fn descriptor_bytes(d: &Descriptor) -> [u8; DESCRIPTOR_BYTES] {
    let mut out = [0u8; DESCRIPTOR_BYTES];
    for (c, w) in out.chunks_exact_mut(8).zip(d) {
        c.copy_from_slice(&w.to_le_bytes());
    }
    out
}

/// Byte-lexicographic order of descriptors (numpy's `unique(axis=0)` order).
fn byte_order(a: &Descriptor, b: &Descriptor) -> std::cmp::Ordering {
    a.iter().map(|w| w.swap_bytes()).cmp(b.iter().map(|w| w.swap_bytes()))
}

// --- BoW vectors ----------------------------------------------------------------------------

/// A sparse, L1-normalised TF-IDF vector: strictly increasing `words`, positive `weights`
/// summing to 1 (or both empty).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BowVector {
    pub words: Vec<u32>,
    pub weights: Vec<f64>,
}

impl BowVector {
    /// Checks the invariants of a vector built elsewhere (`name` names it in errors): equal
    /// lengths, strictly increasing words below `num_words` (when given), finite weights.
    pub fn new(words: Vec<u32>, weights: Vec<f64>, num_words: Option<usize>, name: &str) -> Result<Self> {
        if words.len() != weights.len() {
            return Err(Error::invalid(
                name,
                format!("words and weights of equal length, got {} and {}", words.len(), weights.len()),
            ));
        }
        if let Some(i) = words.windows(2).position(|w| w[0] >= w[1]) {
            return Err(Error::invalid(name, format!("strictly increasing words; entry {} is not", i + 1)));
        }
        if let (Some(n), Some(&last)) = (num_words, words.last()) {
            if last as usize >= n {
                return Err(Error::invalid(name, format!("word ids below the vocabulary's {n} words, got {last}")));
            }
        }
        if let Some(i) = weights.iter().position(|w| !w.is_finite()) {
            return Err(Error::invalid(name, format!("finite weights; entry {i} is {}", weights[i])));
        }
        Ok(BowVector { words, weights })
    }

    pub fn len(&self) -> usize {
        self.words.len()
    }

    pub fn is_empty(&self) -> bool {
        self.words.is_empty()
    }
}

/// DBoW2's L1 score of two L1-normalised vectors, `Σᵢ min(vᵢ, wᵢ)` over shared words.
pub fn score(a: &BowVector, b: &BowVector) -> f64 {
    let (mut i, mut j, mut s) = (0, 0, 0.0);
    while i < a.words.len() && j < b.words.len() {
        match a.words[i].cmp(&b.words[j]) {
            std::cmp::Ordering::Less => i += 1,
            std::cmp::Ordering::Greater => j += 1,
            std::cmp::Ordering::Equal => {
                s += a.weights[i].min(b.weights[j]);
                i += 1;
                j += 1;
            }
        }
    }
    s
}

// --- vocabulary ---------------------------------------------------------------------------

/// A vocabulary tree. Node 0 is the root (its centre is unused); nodes are in
/// breadth-first order and the children of node `i` are the `child_count[i]` consecutive
/// nodes from `first_child[i]`; the leaves, in node order, are the words `0..W`.
#[derive(Clone, Debug, PartialEq)]
pub struct Vocabulary {
    k: usize,
    levels: usize,
    centroids: Vec<Descriptor>,
    child_count: Vec<u8>,
    first_child: Vec<u32>,
    node_word: Vec<i32>,
    idf: Vec<f64>,
    info: String,
}

impl Vocabulary {
    /// Builds and validates a tree from its canonical parts: one centre and one child count
    /// per node (breadth-first, children consecutive), one IDF weight per leaf, and a free
    /// UTF-8 `info` text (JSON in mambavo's files).
    pub fn from_parts(
        k: usize,
        levels: usize,
        centroids: Vec<Descriptor>,
        child_count: Vec<u8>,
        idf: Vec<f64>,
        info: String,
    ) -> Result<Self> {
        if !(2..=MAX_K).contains(&k) {
            return Err(Error::invalid("k", format!("a branching factor in [2, {MAX_K}], got {k}")));
        }
        if !(1..=MAX_LEVELS).contains(&levels) {
            return Err(Error::invalid("levels", format!("a depth in [1, {MAX_LEVELS}], got {levels}")));
        }
        let n = centroids.len();
        if n < 2 {
            return Err(Error::invalid("centroids", format!("at least 2 nodes (a root and a word), got {n}")));
        }
        if child_count.len() != n {
            return Err(Error::invalid("child_count", format!("one count per node ({n}), got {}", child_count.len())));
        }
        if n > u32::MAX as usize {
            return Err(Error::invalid("centroids", "fewer than 2^32 nodes"));
        }
        let mut first_child = vec![0u32; n];
        let mut depth = vec![0usize; n];
        let mut next = 1usize;
        for i in 0..n {
            let c = child_count[i] as usize;
            if c > k {
                return Err(Error::invalid("tree", format!("at most k = {k} children per node; node {i} has {c}")));
            }
            if c == 0 {
                continue;
            }
            if next <= i || next + c > n {
                return Err(Error::invalid(
                    "tree",
                    format!("children after their parent in breadth-first order and within the {n} nodes; node {i} is not"),
                ));
            }
            first_child[i] = next as u32;
            for ch in next..next + c {
                depth[ch] = depth[i] + 1;
                if depth[ch] > levels {
                    return Err(Error::invalid("tree", format!("a depth of at most levels = {levels}; node {ch} is deeper")));
                }
            }
            next += c;
        }
        if next != n {
            return Err(Error::invalid("tree", format!("every node except the root to have a parent; {} have none", n - next)));
        }
        let mut node_word = vec![-1i32; n];
        let mut words = 0usize;
        for i in 0..n {
            if child_count[i] == 0 {
                node_word[i] = words as i32;
                words += 1;
            }
        }
        if idf.len() != words {
            return Err(Error::invalid("idf", format!("one weight per word ({words}), got {}", idf.len())));
        }
        if let Some(i) = idf.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err(Error::invalid("idf", format!("finite non-negative weights; word {i} has {}", idf[i])));
        }
        Ok(Vocabulary { k, levels, centroids, child_count, first_child, node_word, idf, info })
    }

    /// Builds a tree from the table form that Python holds: `children` (n × k, row-major,
    /// −1 for none) and `node_word` (n, −1 on inner nodes). The table must be in the
    /// canonical layout (children consecutive, breadth-first; leaves numbered in node order).
    pub fn from_table(
        k: usize,
        levels: usize,
        centroids: Vec<Descriptor>,
        children: &[i32],
        node_word: &[i32],
        idf: Vec<f64>,
        info: String,
    ) -> Result<Self> {
        let n = centroids.len();
        if k == 0 || children.len() != n * k {
            return Err(Error::invalid("children", format!("shape ({n}, {k}), got {} values", children.len())));
        }
        if node_word.len() != n {
            return Err(Error::invalid("node_word", format!("shape ({n},), got ({},)", node_word.len())));
        }
        let mut counts = Vec::with_capacity(n);
        let mut next = 1i64;
        for (i, row) in children.chunks_exact(k).enumerate() {
            let c = row.iter().take_while(|&&v| v >= 0).count();
            let canonical = row[c..].iter().all(|&v| v == -1)
                && row[..c].iter().enumerate().all(|(j, &v)| v as i64 == next + j as i64);
            if !canonical {
                return Err(Error::invalid(
                    "children",
                    format!(
                        "each node's children consecutive, in breadth-first order, then -1 \
                         (the layout Vocabulary.train writes); row {i} is {row:?}"
                    ),
                ));
            }
            if c > 0 {
                next += c as i64;
            }
            counts.push(c.min(MAX_K) as u8);
        }
        let voc = Vocabulary::from_parts(k, levels, centroids, counts, idf, info)?;
        if voc.node_word != node_word {
            return Err(Error::invalid("node_word", "the leaves numbered 0..W-1 in node order and -1 on inner nodes"));
        }
        Ok(voc)
    }

    pub fn k(&self) -> usize {
        self.k
    }
    pub fn levels(&self) -> usize {
        self.levels
    }
    pub fn num_nodes(&self) -> usize {
        self.centroids.len()
    }
    pub fn num_words(&self) -> usize {
        self.idf.len()
    }
    pub fn centroids(&self) -> &[Descriptor] {
        &self.centroids
    }
    pub fn child_count(&self) -> &[u8] {
        &self.child_count
    }
    pub fn node_word(&self) -> &[i32] {
        &self.node_word
    }
    pub fn idf(&self) -> &[f64] {
        &self.idf
    }
    pub fn info(&self) -> &str {
        &self.info
    }

    /// The (n × k) children table, −1 for none.
    pub fn children_table(&self) -> Vec<i32> {
        let mut out = vec![-1i32; self.num_nodes() * self.k];
        for (i, row) in out.chunks_exact_mut(self.k).enumerate() {
            let f = self.first_child[i] as i32;
            for (j, v) in row.iter_mut().take(self.child_count[i] as usize).enumerate() {
                *v = f + j as i32;
            }
        }
        out
    }

    /// The word of one descriptor.
    #[inline(always)]
    pub fn word(&self, d: &Descriptor) -> u32 {
        let mut node = 0usize;
        loop {
            let c = self.child_count[node] as usize;
            if c == 0 {
                return self.node_word[node] as u32;
            }
            let f = self.first_child[node] as usize;
            let mut best = f;
            let mut best_d = u32::MAX;
            for (j, cen) in self.centroids[f..f + c].iter().enumerate() {
                let h = hamming(d, cen);
                if h < best_d {
                    best_d = h;
                    best = f + j;
                }
            }
            node = best;
        }
    }

    /// The words of many descriptors (in parallel for long batches).
    pub fn words(&self, descs: &[Descriptor]) -> Vec<u32> {
        let mut out = vec![0u32; descs.len()];
        if descs.len() >= PARALLEL_MIN {
            out.par_chunks_mut(CHUNK).zip(descs.par_chunks(CHUNK)).for_each(|(o, d)| self.words_into(d, o));
        } else {
            self.words_into(descs, &mut out);
        }
        out
    }

    fn words_into(&self, descs: &[Descriptor], out: &mut [u32]) {
        #[cfg(target_arch = "x86_64")]
        if has_popcnt() {
            // SAFETY: the CPU has POPCNT (checked at run time).
            unsafe { self.words_into_popcnt(descs, out) };
            return;
        }
        for (o, d) in out.iter_mut().zip(descs) {
            *o = self.word(d);
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "popcnt")]
    unsafe fn words_into_popcnt(&self, descs: &[Descriptor], out: &mut [u32]) {
        for (o, d) in out.iter_mut().zip(descs) {
            *o = self.word(d);
        }
    }

    /// The L1-normalised TF-IDF vector of one image's descriptors: tf = count / N,
    /// weight tf·idf, zero weights dropped, then divided by their sum.
    pub fn transform(&self, descs: &[Descriptor]) -> BowVector {
        if descs.is_empty() {
            return BowVector::default();
        }
        let mut w = self.words(descs);
        w.sort_unstable();
        let n = descs.len() as f64;
        let mut words = Vec::new();
        let mut weights = Vec::new();
        let mut i = 0;
        while i < w.len() {
            let mut j = i + 1;
            while j < w.len() && w[j] == w[i] {
                j += 1;
            }
            let v = ((j - i) as f64 / n) * self.idf[w[i] as usize];
            if v > 0.0 {
                words.push(w[i]);
                weights.push(v);
            }
            i = j;
        }
        let total: f64 = weights.iter().sum();
        if total <= 0.0 {
            return BowVector::default();
        }
        for v in &mut weights {
            *v /= total;
        }
        BowVector { words, weights }
    }

    // --- binary file --------------------------------------------------------------------

    /// The `.bin` encoding (header, then little-endian arrays; see the module docs).
    pub fn to_bytes(&self) -> Vec<u8> {
        let n = self.num_nodes();
        let w = self.num_words();
        let mut payload = Vec::with_capacity(n * 33 + w * 8 + self.info.len());
        for c in &self.centroids {
            payload.extend_from_slice(&descriptor_bytes(c));
        }
        payload.extend_from_slice(&self.child_count);
        for v in &self.idf {
            payload.extend_from_slice(&v.to_le_bytes());
        }
        payload.extend_from_slice(self.info.as_bytes());
        let mut out = Vec::with_capacity(HEADER_BYTES + payload.len());
        out.extend_from_slice(MAGIC);
        for v in [FORMAT_VERSION, self.k as u32, self.levels as u32, n as u32, w as u32, self.info.len() as u32] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&fnv1a64(&payload).to_le_bytes());
        out.extend_from_slice(&payload);
        out
    }

    /// Decodes and validates a `.bin` encoding; `name` (the file) names every error.
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Self> {
        let bad = |what: String| Error::invalid(name, what);
        if bytes.len() < HEADER_BYTES {
            if !bytes.is_empty() && !MAGIC.starts_with(&bytes[..bytes.len().min(8)]) {
                return Err(bad("not a mambavo vocabulary file (bad magic)".into()));
            }
            return Err(bad(format!("truncated: {} bytes, the header alone needs {HEADER_BYTES}", bytes.len())));
        }
        if &bytes[..8] != MAGIC {
            return Err(bad(format!("not a mambavo vocabulary file (magic {:?}, expected {:?})", &bytes[..8], MAGIC)));
        }
        let u32_at = |o: usize| u32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]);
        let version = u32_at(8);
        if version != FORMAT_VERSION {
            return Err(bad(format!("unsupported format version {version} (this build reads {FORMAT_VERSION})")));
        }
        let (k, levels, n, w, info_len) =
            (u32_at(12) as u64, u32_at(16) as u64, u32_at(20) as u64, u32_at(24) as u64, u32_at(28) as u64);
        let checksum = u64::from_le_bytes(bytes[32..40].try_into().expect("8 bytes"));
        let expected = HEADER_BYTES as u64 + n * 33 + w * 8 + info_len;
        let actual = bytes.len() as u64;
        if actual < expected {
            return Err(bad(format!(
                "truncated: {actual} bytes, the header (k={k}, L={levels}, {n} nodes, {w} words) needs {expected}"
            )));
        }
        if actual > expected {
            return Err(bad(format!("corrupt: {} unexpected trailing bytes", actual - expected)));
        }
        let payload = &bytes[HEADER_BYTES..];
        if fnv1a64(payload) != checksum {
            return Err(bad("corrupt: checksum mismatch".into()));
        }
        let (n, w, info_len) = (n as usize, w as usize, info_len as usize);
        let (cen, rest) = payload.split_at(n * DESCRIPTOR_BYTES);
        let (counts, rest) = rest.split_at(n);
        let (idf_bytes, info_bytes) = rest.split_at(w * 8);
        debug_assert_eq!(info_bytes.len(), info_len);
        let centroids = cen.chunks_exact(DESCRIPTOR_BYTES).map(descriptor).collect();
        let idf = idf_bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect();
        let info = std::str::from_utf8(info_bytes).map_err(|e| bad(format!("corrupt: info is not UTF-8 ({e})")))?;
        let voc = Vocabulary::from_parts(k as usize, levels as usize, centroids, counts.to_vec(), idf, info.to_string())
            .map_err(|e| bad(format!("corrupt tree: {e}")))?;
        if voc.num_words() != w {
            return Err(bad(format!("corrupt: the header says {w} words, the tree has {}", voc.num_words())));
        }
        Ok(voc)
    }

    /// Writes the `.bin` file.
    pub fn save(&self, path: &Path) -> Result<()> {
        std::fs::write(path, self.to_bytes())
            .map_err(|e| Error::invalid(format!("'{}'", path.display()), format!("a writable path ({e})")))
    }

    /// Reads a `.bin` file; every failure names the file.
    pub fn load(path: &Path) -> Result<Self> {
        let name = format!("'{}'", path.display());
        let bytes = std::fs::read(path).map_err(|e| Error::invalid(&name, format!("a readable vocabulary file ({e})")))?;
        Vocabulary::from_bytes(&bytes, &name)
    }
}

/// 64-bit FNV-1a over a byte string (the `.bin` checksum).
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

// --- inverted-file database ---------------------------------------------------------------

/// One database hit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Insertion position of the entry.
    pub slot: usize,
    pub key: i64,
    pub timestamp: f64,
    pub score: f64,
}

/// An inverted file over BoW vectors; entries carry a unique integer key and a timestamp.
#[derive(Clone, Debug, Default)]
pub struct Database {
    num_words: usize,
    inverted: Vec<Vec<(u32, f64)>>,
    keys: Vec<i64>,
    timestamps: Vec<f64>,
    vectors: Vec<BowVector>,
    slot_of: HashMap<i64, usize>,
}

impl Database {
    pub fn new(num_words: usize) -> Self {
        Database { num_words, inverted: vec![Vec::new(); num_words], ..Default::default() }
    }

    pub fn len(&self) -> usize {
        self.keys.len()
    }
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }
    pub fn keys(&self) -> &[i64] {
        &self.keys
    }
    pub fn slot(&self, key: i64) -> Option<usize> {
        self.slot_of.get(&key).copied()
    }
    pub fn vector(&self, slot: usize) -> &BowVector {
        &self.vectors[slot]
    }

    /// Adds an entry; its words must be below the vocabulary's word count.
    pub fn add(&mut self, key: i64, timestamp: f64, bow: BowVector) -> Result<usize> {
        if self.slot_of.contains_key(&key) {
            return Err(Error::invalid("key", format!("a key not yet in the database; {key} is already in it")));
        }
        if !timestamp.is_finite() {
            return Err(Error::invalid("timestamp", format!("a finite number, got {timestamp}")));
        }
        if let Some(&w) = bow.words.iter().find(|&&w| w as usize >= self.num_words) {
            return Err(Error::invalid("bow", format!("word ids below {}, got {w}", self.num_words)));
        }
        let slot = self.keys.len();
        if slot >= u32::MAX as usize {
            return Err(Error::invalid("database", "fewer than 2^32 entries"));
        }
        for (&w, &v) in bow.words.iter().zip(&bow.weights) {
            self.inverted[w as usize].push((slot as u32, v));
        }
        self.slot_of.insert(key, slot);
        self.keys.push(key);
        self.timestamps.push(timestamp);
        self.vectors.push(bow);
        Ok(slot)
    }

    /// L1 scores of `bow` against every entry (insertion order). Each entry's sum runs over
    /// the query's words in increasing order.
    pub fn scores(&self, bow: &BowVector) -> Vec<f64> {
        let mut s = vec![0.0; self.len()];
        for (&w, &q) in bow.words.iter().zip(&bow.weights) {
            if let Some(list) = self.inverted.get(w as usize) {
                for &(slot, v) in list {
                    s[slot as usize] += q.min(v);
                }
            }
        }
        s
    }

    /// The entries that `keep(key, timestamp)` accepts and whose score passes `min_score`
    /// (≥ `min_score` when it is positive, > 0 otherwise), best first (ties: smaller key
    /// first), at most `max_results` of them.
    pub fn query<F: Fn(i64, f64) -> bool>(
        &self,
        bow: &BowVector,
        max_results: Option<usize>,
        min_score: f64,
        keep: F,
    ) -> Vec<Hit> {
        let s = self.scores(bow);
        let mut hits: Vec<Hit> = s
            .iter()
            .enumerate()
            .filter(|&(_, &v)| if min_score <= 0.0 { v > 0.0 } else { v >= min_score })
            .filter(|&(i, _)| keep(self.keys[i], self.timestamps[i]))
            .map(|(i, &v)| Hit { slot: i, key: self.keys[i], timestamp: self.timestamps[i], score: v })
            .collect();
        let order = |a: &Hit, b: &Hit| b.score.total_cmp(&a.score).then(a.key.cmp(&b.key));
        if let Some(m) = max_results {
            if m == 0 {
                return Vec::new();
            }
            if hits.len() > m {
                hits.select_nth_unstable_by(m - 1, order);
                hits.truncate(m);
            }
        }
        hits.sort_unstable_by(order);
        hits
    }
}

// --- training -----------------------------------------------------------------------------

/// Options of [`train`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrainOptions {
    pub k: usize,
    pub levels: usize,
    pub seed: u64,
    /// Lloyd iterations per node (stops early when the assignment does not change).
    pub iterations: usize,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions { k: 10, levels: 4, seed: 0, iterations: 10 }
    }
}

/// The generator of node `node` for training seed `seed`.
fn node_rng(seed: u64, node: usize) -> SplitMix64 {
    let mut a = SplitMix64::new(seed ^ 0x6D61_6D62_6176_6F21);
    let mut b = SplitMix64::new((node as u64).wrapping_add(0x5EED));
    SplitMix64::new(a.next_u64() ^ b.next_u64().rotate_left(17))
}

/// Bitwise majority of a set of descriptors (ties give 0).
fn majority(counts: &[u32; 256], size: usize) -> Descriptor {
    let mut d = [0u64; 4];
    for (w, out) in d.iter_mut().enumerate() {
        for b in 0..64 {
            if 2 * counts[w * 64 + b] as usize > size {
                *out |= 1u64 << b;
            }
        }
    }
    d
}

/// Adds one descriptor's bits to per-bit counts, one add per bit (the reference for
/// `BitCounter`).
#[cfg(test)]
fn add_bits(counts: &mut [u32; 256], d: &Descriptor) {
    for (w, &x) in d.iter().enumerate() {
        for (b, v) in counts[w * 64..w * 64 + 64].iter_mut().enumerate() {
            *v += ((x >> b) & 1) as u32;
        }
    }
}

/// Per-bit counts of a stream of descriptors, bit-sliced: eight bit planes hold a vertical
/// 8-bit counter for each of the 256 positions, so adding a descriptor is a ripple-carry
/// add (usually one or two planes deep), and the planes are emptied into `counts` every
/// 255 descriptors.
#[derive(Clone)]
struct BitCounter {
    planes: [[u64; 4]; 8],
    pending: u32,
    counts: [u32; 256],
}

impl BitCounter {
    fn new() -> Self {
        BitCounter { planes: [[0; 4]; 8], pending: 0, counts: [0; 256] }
    }

    #[inline]
    fn add(&mut self, d: &Descriptor) {
        let mut carry = *d;
        for plane in self.planes.iter_mut() {
            let mut any = 0u64;
            for (p, c) in plane.iter_mut().zip(carry.iter_mut()) {
                let next = *p & *c;
                *p ^= *c;
                *c = next;
                any |= next;
            }
            if any == 0 {
                break;
            }
        }
        self.pending += 1;
        if self.pending == 255 {
            self.flush();
        }
    }

    fn flush(&mut self) {
        for (level, plane) in self.planes.iter_mut().enumerate() {
            for (w, x) in plane.iter_mut().enumerate() {
                let mut bits = *x;
                while bits != 0 {
                    self.counts[w * 64 + bits.trailing_zeros() as usize] += 1 << level;
                    bits &= bits - 1;
                }
                *x = 0;
            }
        }
        self.pending = 0;
    }

    fn finish(mut self) -> [u32; 256] {
        self.flush();
        self.counts
    }
}

/// Bit counts per cluster (`k` × 256) of `descs` under `assign` (in parallel chunks for
/// large sets; integer sums, so the counts do not depend on the chunking).
fn cluster_bits(descs: &[Descriptor], assign: &[u32], k: usize) -> Vec<[u32; 256]> {
    let count = |ds: &[Descriptor], a: &[u32]| {
        let mut c = vec![BitCounter::new(); k];
        for (d, &j) in ds.iter().zip(a) {
            c[j as usize].add(d);
        }
        c.into_iter().map(BitCounter::finish).collect::<Vec<_>>()
    };
    if descs.len() < PARALLEL_MIN {
        return count(descs, assign);
    }
    descs
        .par_chunks(CHUNK)
        .zip(assign.par_chunks(CHUNK))
        .map(|(d, a)| count(d, a))
        .reduce(
            || vec![[0u32; 256]; k],
            |mut x, y| {
                for (cx, cy) in x.iter_mut().zip(&y) {
                    for (a, b) in cx.iter_mut().zip(cy) {
                        *a += b;
                    }
                }
                x
            },
        )
}

#[cfg(target_arch = "x86_64")]
fn has_popcnt() -> bool {
    std::arch::is_x86_feature_detected!("popcnt")
}

#[inline(always)]
fn nearest(d: &Descriptor, centres: &[Descriptor]) -> u32 {
    let mut best = 0u32;
    let mut best_d = u32::MAX;
    for (j, c) in centres.iter().enumerate() {
        let h = hamming(d, c);
        if h < best_d {
            best_d = h;
            best = j as u32;
        }
    }
    best
}

fn assign_chunk(descs: &[Descriptor], centres: &[Descriptor], out: &mut [u32]) {
    #[cfg(target_arch = "x86_64")]
    if has_popcnt() {
        // SAFETY: the CPU has POPCNT (checked at run time).
        unsafe { assign_chunk_popcnt(descs, centres, out) };
        return;
    }
    for (o, d) in out.iter_mut().zip(descs) {
        *o = nearest(d, centres);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
unsafe fn assign_chunk_popcnt(descs: &[Descriptor], centres: &[Descriptor], out: &mut [u32]) {
    for (o, d) in out.iter_mut().zip(descs) {
        *o = nearest(d, centres);
    }
}

/// `dmin[i] = H(descs[i], c)` (`first`) or `min(dmin[i], H(descs[i], c))`.
fn distance_chunk(descs: &[Descriptor], c: &Descriptor, dmin: &mut [u32], first: bool) {
    #[cfg(target_arch = "x86_64")]
    if has_popcnt() {
        // SAFETY: the CPU has POPCNT (checked at run time).
        unsafe { distance_chunk_popcnt(descs, c, dmin, first) };
        return;
    }
    for (o, d) in dmin.iter_mut().zip(descs) {
        let h = hamming(d, c);
        *o = if first { h } else { (*o).min(h) };
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
unsafe fn distance_chunk_popcnt(descs: &[Descriptor], c: &Descriptor, dmin: &mut [u32], first: bool) {
    for (o, d) in dmin.iter_mut().zip(descs) {
        let h = hamming(d, c);
        *o = if first { h } else { (*o).min(h) };
    }
}

fn assign_all(descs: &[Descriptor], centres: &[Descriptor], out: &mut [u32]) {
    if descs.len() < PARALLEL_MIN {
        assign_chunk(descs, centres, out);
    } else {
        out.par_chunks_mut(CHUNK).zip(descs.par_chunks(CHUNK)).for_each(|(o, ds)| assign_chunk(ds, centres, o));
    }
}

/// k-majority clustering of `descs`: the member positions and the centre of each
/// non-empty cluster, in cluster order.
fn kmajority(descs: &[Descriptor], k: usize, iterations: usize, rng: &mut SplitMix64) -> Vec<(Descriptor, Vec<u32>)> {
    let m = descs.len();
    // k-means++ seeding: D² sampling on Hamming distances (integer weights).
    let mut centres = vec![descs[rng.below_exact(m as u64) as usize]];
    let mut dmin: Vec<u32> = vec![0; m];
    let update = |dmin: &mut [u32], c: &Descriptor, first: bool| {
        if m < PARALLEL_MIN {
            distance_chunk(descs, c, dmin, first);
        } else {
            dmin.par_chunks_mut(CHUNK)
                .zip(descs.par_chunks(CHUNK))
                .for_each(|(o, ds)| distance_chunk(ds, c, o, first));
        }
    };
    update(&mut dmin, &centres[0], true);
    for _ in 1..k {
        let total: u64 = dmin.iter().map(|&d| (d as u64) * (d as u64)).sum();
        if total == 0 {
            break;
        }
        let r = rng.below_exact(total);
        let mut acc = 0u64;
        let mut pick = m - 1;
        for (i, &d) in dmin.iter().enumerate() {
            acc += (d as u64) * (d as u64);
            if acc > r {
                pick = i;
                break;
            }
        }
        let c = descs[pick];
        centres.push(c);
        update(&mut dmin, &c, false);
    }
    let kk = centres.len();
    let mut assign = vec![0u32; m];
    let mut next = vec![0u32; m];
    for it in 0..iterations.max(1) {
        assign_all(descs, &centres, &mut next);
        if it > 0 && next == assign {
            break;
        }
        std::mem::swap(&mut assign, &mut next);
        let bits = cluster_bits(descs, &assign, kk);
        let mut sizes = vec![0usize; kk];
        for &a in &assign {
            sizes[a as usize] += 1;
        }
        for j in 0..kk {
            if sizes[j] > 0 {
                centres[j] = majority(&bits[j], sizes[j]);
            }
        }
    }
    assign_all(descs, &centres, &mut assign);
    let bits = cluster_bits(descs, &assign, kk);
    let mut groups: Vec<Vec<u32>> = vec![Vec::new(); kk];
    for (i, &a) in assign.iter().enumerate() {
        groups[a as usize].push(i as u32);
    }
    groups
        .into_iter()
        .zip(bits.iter())
        .filter(|(g, _)| !g.is_empty())
        .map(|(g, b)| (majority(b, g.len()), g))
        .collect()
}

/// The distinct descriptors among `descs` in byte order, when there are at most `k`.
fn few_distinct(descs: &[Descriptor], k: usize) -> Option<Vec<Descriptor>> {
    let mut seen: Vec<Descriptor> = Vec::with_capacity(k + 1);
    for d in descs {
        if !seen.contains(d) {
            if seen.len() == k {
                return None;
            }
            seen.push(*d);
        }
    }
    seen.sort_by(byte_order);
    Some(seen)
}

/// How a node is split: each child's centre, members (indices into the training set) and
/// whether it may be split further.
type Split = Vec<(Descriptor, Vec<u32>, bool)>;

fn split_node(all: &[Descriptor], members: &[u32], node: usize, o: &TrainOptions) -> Split {
    let descs: Vec<Descriptor> = members.iter().map(|&i| all[i as usize]).collect();
    if let Some(uniq) = few_distinct(&descs, o.k) {
        if uniq.len() <= 1 {
            return Vec::new();
        }
        // One leaf per distinct descriptor.
        return uniq
            .iter()
            .map(|u| {
                let g = members.iter().zip(&descs).filter(|(_, d)| *d == u).map(|(&i, _)| i).collect();
                (*u, g, false)
            })
            .collect();
    }
    let mut rng = node_rng(o.seed, node);
    kmajority(&descs, o.k, o.iterations, &mut rng)
        .into_iter()
        .map(|(c, g)| (c, g.iter().map(|&p| members[p as usize]).collect(), true))
        .collect()
}

/// Trains a vocabulary on the descriptors of several images: `images[i]` is the range of
/// image `i` in `descs` (empty images are ignored). The tree is grown level by level; a
/// node with at most `k` distinct descriptors gets one leaf per distinct descriptor; IDF
/// counts the images in which each word occurs, `idf = ln(N / nᵢ)` (0 for unseen words).
/// The result depends on the inputs and options only, not on the number of threads.
pub fn train(descs: &[Descriptor], images: &[std::ops::Range<usize>], o: &TrainOptions, info: String) -> Result<Vocabulary> {
    if !(2..=MAX_K).contains(&o.k) {
        return Err(Error::invalid("k", format!("a branching factor in [2, {MAX_K}], got {}", o.k)));
    }
    if !(1..=MAX_LEVELS).contains(&o.levels) {
        return Err(Error::invalid("levels", format!("a depth in [1, {MAX_LEVELS}], got {}", o.levels)));
    }
    if o.iterations == 0 {
        return Err(Error::invalid("iterations", "at least 1"));
    }
    if descs.len() >= u32::MAX as usize {
        return Err(Error::invalid("descriptors", "fewer than 2^32 descriptors"));
    }
    if let Some(r) = images.iter().find(|r| r.start > r.end || r.end > descs.len()) {
        return Err(Error::invalid("images", format!("ranges within the {} descriptors, got {r:?}", descs.len())));
    }
    let images: Vec<_> = images.iter().filter(|r| !r.is_empty()).cloned().collect();
    if images.len() < 2 {
        return Err(Error::invalid("descriptors", "descriptors from at least 2 images"));
    }
    let used: Vec<u32> = {
        let mut v: Vec<u32> = images.iter().flat_map(|r| r.start as u32..r.end as u32).collect();
        v.sort_unstable();
        v.dedup();
        v
    };
    if used.iter().all(|&i| descs[i as usize] == descs[used[0] as usize]) {
        return Err(Error::invalid("descriptors", "at least 2 distinct descriptors"));
    }
    let mut centroids = vec![[0u64; 4]];
    let mut counts = vec![0u8];
    let mut frontier: Vec<(usize, Vec<u32>)> = vec![(0, used)];
    for _level in 0..o.levels {
        if frontier.is_empty() {
            break;
        }
        let splits: Vec<Split> = frontier.par_iter().map(|(node, members)| split_node(descs, members, *node, o)).collect();
        let mut next = Vec::new();
        for ((node, _), split) in frontier.iter().zip(splits) {
            counts[*node] = split.len() as u8;
            for (c, members, expand) in split {
                let id = centroids.len();
                centroids.push(c);
                counts.push(0);
                if expand {
                    next.push((id, members));
                }
            }
        }
        frontier = next;
    }
    let n = centroids.len();
    let num_words = counts.iter().filter(|&&c| c == 0).count();
    let provisional = Vocabulary::from_parts(o.k, o.levels, centroids, counts, vec![0.0; num_words], String::new())?;
    debug_assert_eq!(provisional.num_nodes(), n);
    let per_image: Vec<Vec<u32>> = images
        .par_iter()
        .map(|r| {
            let mut w = provisional.words(&descs[r.clone()]);
            w.sort_unstable();
            w.dedup();
            w
        })
        .collect();
    let mut docs = vec![0u64; num_words];
    for w in per_image.iter().flatten() {
        docs[*w as usize] += 1;
    }
    let total = images.len() as f64;
    let idf = docs.iter().map(|&d| if d > 0 { (total / d as f64).ln() } else { 0.0 }).collect();
    let Vocabulary { k, levels, centroids, child_count, .. } = provisional;
    Vocabulary::from_parts(k, levels, centroids, child_count, idf, info)
}


#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dispatched_loops_equal_the_plain_ones() {
        let mut rng = SplitMix64::new(9);
        let d: Vec<Descriptor> = (0..5000).map(|_| [rng.next_u64(), rng.next_u64(), rng.next_u64(), rng.next_u64()]).collect();
        let c = &d[..8];
        let mut a = vec![0u32; d.len()];
        assign_chunk(&d, c, &mut a);
        assert!(a.iter().zip(&d).all(|(&j, x)| j == nearest(x, c)));
        let mut m = vec![0u32; d.len()];
        distance_chunk(&d, &c[3], &mut m, true);
        assert!(m.iter().zip(&d).all(|(&h, x)| h == hamming(x, &c[3])));
    }

    #[test]
    fn bit_sliced_counts_equal_direct_counts() {
        let mut rng = SplitMix64::new(3);
        for &(n, k, dense) in &[(3000usize, 5usize, false), (40_000, 8, false), (1000, 2, true)] {
            let d: Vec<Descriptor> = (0..n)
                .map(|_| if dense { [u64::MAX; 4] } else { [rng.next_u64(), rng.next_u64(), rng.next_u64(), rng.next_u64()] })
                .collect();
            let a: Vec<u32> = (0..n).map(|_| rng.below_exact(k as u64) as u32).collect();
            let mut direct = vec![[0u32; 256]; k];
            for (x, &j) in d.iter().zip(&a) {
                add_bits(&mut direct[j as usize], x);
            }
            assert_eq!(cluster_bits(&d, &a, k), direct);
        }
    }
}
