//! Reader and writer of the g2o text format: `VERTEX_SE3:QUAT`, `EDGE_SE3:QUAT`,
//! `VERTEX_SE2`, `EDGE_SE2` and `FIX` records.
//!
//! - `VERTEX_SE3:QUAT id x y z qx qy qz qw` (the pose `T_wi`);
//! - `EDGE_SE3:QUAT i j x y z qx qy qz qw I11 I12 … I16 I22 … I66` (the measurement
//!   `Z ≈ T_i⁻¹ T_j` and the upper triangle of the 6×6 information, row-major, in g2o's
//!   `[t, q]` order, which this crate reads as its tangent order `[ρ, φ]`);
//! - `VERTEX_SE2 id x y θ`, `EDGE_SE2 i j dx dy dθ I11 I12 I13 I22 I23 I33`;
//! - `FIX id …` (constant vertices). Blank lines and lines starting with `#` are skipped.
//!
//! Every malformed line is an error that names its line number: an unknown record, a wrong
//! number of fields, a token that is not a number (or not finite), a quaternion that is not
//! unit to 1e-3 (within that it is normalised, unless unit to 1e-15 already), an edge or FIX naming an unknown vertex, a
//! repeated vertex id, a self-loop, SE(2) mixed with SE(3). Information matrices that are not
//! symmetric positive definite are rejected or repaired according to `InformationPolicy`
//! (`information` module documents the rule).

use super::information::{self, InformationPolicy};
use super::{Edge, Se3Graph};
use crate::error::{Error, Result};
use crate::lie::SE3;
use nalgebra::{Matrix6, SMatrix};
use std::collections::HashMap;
use std::fmt::Write as _;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum G2oKind {
    Se3,
    Se2,
}

impl G2oKind {
    /// Values per pose: 7 (`[x y z qx qy qz qw]`) or 3 (`[x y θ]`).
    pub fn pose_len(&self) -> usize {
        match self {
            G2oKind::Se3 => 7,
            G2oKind::Se2 => 3,
        }
    }
    /// Side of the information matrix: 6 or 3.
    pub fn info_dim(&self) -> usize {
        match self {
            G2oKind::Se3 => 6,
            G2oKind::Se2 => 3,
        }
    }
    pub fn as_str(&self) -> &'static str {
        match self {
            G2oKind::Se3 => "se3",
            G2oKind::Se2 => "se2",
        }
    }
}

/// A g2o graph as flat arrays: vertex `k` has g2o id `ids[k]`; edges hold vertex indices.
#[derive(Clone, Debug, PartialEq)]
pub struct G2oGraph {
    pub kind: G2oKind,
    pub ids: Vec<i64>,
    /// `n × pose_len`.
    pub poses: Vec<f64>,
    /// `(i, j)` vertex indices per edge.
    pub edges: Vec<(usize, usize)>,
    /// `m × pose_len`.
    pub measurements: Vec<f64>,
    /// `m × d × d`, row-major, symmetric.
    pub information: Vec<f64>,
    /// Vertex indices named by FIX records.
    pub fixed: Vec<usize>,
    /// Edges whose information was repaired (policy `Repair`), ascending.
    pub repaired: Vec<usize>,
}

struct Line<'a> {
    number: usize,
    tokens: Vec<&'a str>,
}

fn line_err(source: &str, line: usize, msg: impl std::fmt::Display) -> Error {
    Error::invalid(source, format!("line {line}: {msg}"))
}

impl Line<'_> {
    fn expect_len(&self, source: &str, n: usize) -> Result<()> {
        let got = self.tokens.len() - 1;
        if got != n {
            return Err(line_err(
                source,
                self.number,
                format!("{} needs {n} fields after the tag, got {got}", self.tokens[0]),
            ));
        }
        Ok(())
    }

    fn id(&self, source: &str, k: usize) -> Result<i64> {
        let t = self.tokens[k];
        t.parse::<i64>()
            .map_err(|_| line_err(source, self.number, format!("field {k} ('{t}') is not an integer vertex id")))
    }

    fn numbers(&self, source: &str, from: usize, n: usize) -> Result<Vec<f64>> {
        (from..from + n)
            .map(|k| {
                let t = self.tokens[k];
                match t.parse::<f64>() {
                    Ok(v) if v.is_finite() => Ok(v),
                    Ok(_) => Err(line_err(source, self.number, format!("field {k} ('{t}') is not finite"))),
                    Err(_) => Err(line_err(source, self.number, format!("field {k} ('{t}') is not a number"))),
                }
            })
            .collect()
    }
}

fn unit_quaternion(source: &str, line: usize, q: &mut [f64]) -> Result<()> {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if (n - 1.0).abs() > 1e-3 {
        return Err(line_err(
            source,
            line,
            format!("quaternion [qx qy qz qw] has norm {n:.6}; expected a unit quaternion"),
        ));
    }
    // Already unit to rounding (e.g. written by `to_text`): kept, so files round-trip exactly.
    if (n - 1.0).abs() > 1e-15 {
        q.iter_mut().for_each(|v| *v /= n);
    }
    Ok(())
}

/// Fills a symmetric `d × d` row-major matrix from its row-major upper triangle.
fn from_upper(upper: &[f64], d: usize) -> Vec<f64> {
    let mut m = vec![0.0; d * d];
    let mut k = 0;
    for r in 0..d {
        for c in r..d {
            m[r * d + c] = upper[k];
            m[c * d + r] = upper[k];
            k += 1;
        }
    }
    m
}

fn check_info<const D: usize>(m: &mut [f64], policy: InformationPolicy) -> std::result::Result<bool, String> {
    let mat = SMatrix::<f64, D, D>::from_row_slice(m);
    match information::apply(&mat, policy)? {
        None => Ok(false),
        Some(fixed) => {
            for r in 0..D {
                for c in 0..D {
                    m[r * D + c] = fixed[(r, c)];
                }
            }
            Ok(true)
        }
    }
}

/// Parses g2o text; `source` names it in errors (a path, or e.g. "g2o text").
pub fn parse_g2o(text: &str, source: &str, policy: InformationPolicy) -> Result<G2oGraph> {
    if let InformationPolicy::Repair { floor } = policy {
        information::check_floor(floor).map_err(|e| Error::invalid("repair_floor", e))?;
    }
    let mut kind: Option<(G2oKind, usize)> = None;
    let mut ids = Vec::new();
    let mut vertex_line = Vec::new();
    let mut index: HashMap<i64, usize> = HashMap::new();
    let mut poses = Vec::new();
    let mut edge_ids: Vec<(i64, i64, usize)> = Vec::new();
    let mut measurements = Vec::new();
    let mut info = Vec::new();
    let mut repaired = Vec::new();
    let mut fix_ids: Vec<(i64, usize)> = Vec::new();
    for (n0, raw) in text.lines().enumerate() {
        let number = n0 + 1;
        let tokens: Vec<&str> = raw.split_whitespace().collect();
        if tokens.is_empty() || tokens[0].starts_with('#') {
            continue;
        }
        let line = Line { number, tokens };
        let tag = line.tokens[0];
        let this_kind = match tag {
            "VERTEX_SE3:QUAT" | "EDGE_SE3:QUAT" => Some(G2oKind::Se3),
            "VERTEX_SE2" | "EDGE_SE2" => Some(G2oKind::Se2),
            "FIX" => None,
            other => {
                return Err(line_err(
                    source,
                    number,
                    format!(
                        "unknown record '{other}' (supported: VERTEX_SE3:QUAT, EDGE_SE3:QUAT, \
                         VERTEX_SE2, EDGE_SE2, FIX)"
                    ),
                ))
            }
        };
        if let Some(k) = this_kind {
            match kind {
                None => kind = Some((k, number)),
                Some((k0, l0)) if k0 != k => {
                    return Err(line_err(
                        source,
                        number,
                        format!("{tag} mixes {} records with the {} records from line {l0}", k.as_str(), k0.as_str()),
                    ))
                }
                _ => {}
            }
        }
        match tag {
            "VERTEX_SE3:QUAT" | "VERTEX_SE2" => {
                let len = if tag == "VERTEX_SE2" { 3 } else { 7 };
                line.expect_len(source, 1 + len)?;
                let id = line.id(source, 1)?;
                let mut p = line.numbers(source, 2, len)?;
                if len == 7 {
                    unit_quaternion(source, number, &mut p[3..7])?;
                }
                if let Some(&prev) = index.get(&id) {
                    return Err(line_err(
                        source,
                        number,
                        format!("vertex id {id} is already defined on line {}", vertex_line[prev]),
                    ));
                }
                index.insert(id, ids.len());
                ids.push(id);
                vertex_line.push(number);
                poses.extend_from_slice(&p);
            }
            "EDGE_SE3:QUAT" | "EDGE_SE2" => {
                let (len, d) = if tag == "EDGE_SE2" { (3, 3) } else { (7, 6) };
                let n_upper = d * (d + 1) / 2;
                line.expect_len(source, 2 + len + n_upper)?;
                let (a, b) = (line.id(source, 1)?, line.id(source, 2)?);
                if a == b {
                    return Err(line_err(source, number, format!("edge joins vertex {a} to itself")));
                }
                let mut z = line.numbers(source, 3, len)?;
                if len == 7 {
                    unit_quaternion(source, number, &mut z[3..7])?;
                }
                let upper = line.numbers(source, 3 + len, n_upper)?;
                let mut m = from_upper(&upper, d);
                let was_repaired = if d == 6 {
                    check_info::<6>(&mut m, policy)
                } else {
                    check_info::<3>(&mut m, policy)
                }
                .map_err(|why| line_err(source, number, format!("information matrix is {why}")))?;
                if was_repaired {
                    repaired.push(edge_ids.len());
                }
                edge_ids.push((a, b, number));
                measurements.extend_from_slice(&z);
                info.extend_from_slice(&m);
            }
            _ => {
                // FIX
                if line.tokens.len() < 2 {
                    return Err(line_err(source, number, "FIX needs at least one vertex id"));
                }
                for k in 1..line.tokens.len() {
                    fix_ids.push((line.id(source, k)?, number));
                }
            }
        }
    }
    let resolve = |id: i64, line: usize| -> Result<usize> {
        index.get(&id).copied().ok_or_else(|| line_err(source, line, format!("vertex id {id} is not defined")))
    };
    let edges = edge_ids
        .iter()
        .map(|&(a, b, line)| Ok((resolve(a, line)?, resolve(b, line)?)))
        .collect::<Result<Vec<_>>>()?;
    let mut fixed = fix_ids.iter().map(|&(id, line)| resolve(id, line)).collect::<Result<Vec<_>>>()?;
    fixed.sort_unstable();
    fixed.dedup();
    Ok(G2oGraph {
        kind: kind.map_or(G2oKind::Se3, |k| k.0),
        ids,
        poses,
        edges,
        measurements,
        information: info,
        fixed,
        repaired,
    })
}

/// Reads a g2o file (errors name the path and the line).
pub fn read_g2o(path: &str, policy: InformationPolicy) -> Result<G2oGraph> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::invalid("path", format!("a readable g2o file '{path}': {e}")))?;
    parse_g2o(&text, path, policy)
}

/// A number in the shortest form that reads back to the same f64.
fn num(out: &mut String, v: f64) {
    let a = v.abs();
    if v == 0.0 || (1e-4..1e15).contains(&a) {
        let _ = write!(out, " {v}");
    } else {
        let _ = write!(out, " {v:e}");
    }
}

impl G2oGraph {
    /// Checks that the arrays agree in length and the indices are in range.
    pub fn validate(&self) -> Result<()> {
        let (pl, d) = (self.kind.pose_len(), self.kind.info_dim());
        let n = self.ids.len();
        if self.poses.len() != n * pl {
            return Err(Error::invalid("poses", format!("{n} rows of {pl} values, got {} values", self.poses.len())));
        }
        let m = self.edges.len();
        if self.measurements.len() != m * pl {
            return Err(Error::invalid("measurements", format!("{m} rows of {pl} values")));
        }
        if self.information.len() != m * d * d {
            return Err(Error::invalid("information", format!("{m} matrices of {d}×{d}")));
        }
        let mut seen = HashMap::new();
        for (k, id) in self.ids.iter().enumerate() {
            if let Some(prev) = seen.insert(*id, k) {
                return Err(Error::invalid("ids", format!("distinct vertex ids; vertices {prev} and {k} are both {id}")));
            }
        }
        if let Some((k, &(i, j))) = self.edges.iter().enumerate().find(|(_, &(i, j))| i >= n || j >= n || i == j) {
            return Err(Error::invalid("edges", format!("distinct vertex indices in [0, {n}); edge {k} joins {i} and {j}")));
        }
        if let Some(f) = self.fixed.iter().find(|&&f| f >= n) {
            return Err(Error::invalid("fixed", format!("vertex indices in [0, {n}); got {f}")));
        }
        if let Some(k) = self.poses.iter().chain(&self.measurements).chain(&self.information).position(|v| !v.is_finite()) {
            return Err(Error::invalid("graph", format!("finite values (value {k} is not)")));
        }
        Ok(())
    }

    /// The graph as g2o text: vertices, FIX, edges (the upper triangle of each information).
    pub fn to_text(&self) -> Result<String> {
        self.validate()?;
        let (pl, d) = (self.kind.pose_len(), self.kind.info_dim());
        let (vtag, etag) = match self.kind {
            G2oKind::Se3 => ("VERTEX_SE3:QUAT", "EDGE_SE3:QUAT"),
            G2oKind::Se2 => ("VERTEX_SE2", "EDGE_SE2"),
        };
        let mut out = String::with_capacity(64 * self.ids.len() + 256 * self.edges.len());
        for (k, id) in self.ids.iter().enumerate() {
            let _ = write!(out, "{vtag} {id}");
            for &v in &self.poses[k * pl..(k + 1) * pl] {
                num(&mut out, v);
            }
            out.push('\n');
        }
        if !self.fixed.is_empty() {
            out.push_str("FIX");
            for &f in &self.fixed {
                let _ = write!(out, " {}", self.ids[f]);
            }
            out.push('\n');
        }
        for (k, &(i, j)) in self.edges.iter().enumerate() {
            let _ = write!(out, "{etag} {} {}", self.ids[i], self.ids[j]);
            for &v in &self.measurements[k * pl..(k + 1) * pl] {
                num(&mut out, v);
            }
            let m = &self.information[k * d * d..(k + 1) * d * d];
            for r in 0..d {
                for c in r..d {
                    num(&mut out, m[r * d + c]);
                }
            }
            out.push('\n');
        }
        Ok(out)
    }

    /// Writes the graph to `path`.
    pub fn write(&self, path: &str) -> Result<()> {
        let text = self.to_text()?;
        std::fs::write(path, text).map_err(|e| Error::invalid("path", format!("a writable file '{path}': {e}")))
    }

    /// The SE(3) pose graph; the gauge is the FIX vertices, or vertex 0 when there are none.
    pub fn to_se3_graph(&self) -> Result<Se3Graph> {
        self.validate()?;
        if self.kind != G2oKind::Se3 {
            return Err(Error::invalid("graph", "an SE(3) graph (VERTEX_SE3:QUAT records); this one is SE(2)"));
        }
        let poses = self.poses.chunks(7).map(SE3::from_slice).collect();
        let edges = self
            .edges
            .iter()
            .enumerate()
            .map(|(k, &(i, j))| Edge {
                i,
                j,
                measurement: SE3::from_slice(&self.measurements[7 * k..7 * k + 7]),
                information: Matrix6::from_row_slice(&self.information[36 * k..36 * k + 36]),
            })
            .collect();
        let fixed = if self.fixed.is_empty() { vec![0] } else { self.fixed.clone() };
        Ok(Se3Graph { poses, edges, fixed })
    }

    /// A g2o graph of an SE(3) pose graph, with ids `0..n` (FIX from its constant vertices).
    pub fn from_se3_graph(graph: &Se3Graph) -> Self {
        let mut poses = vec![0.0; 7 * graph.poses.len()];
        for (p, o) in graph.poses.iter().zip(poses.chunks_mut(7)) {
            p.write(o);
        }
        let mut measurements = vec![0.0; 7 * graph.edges.len()];
        let mut information = Vec::with_capacity(36 * graph.edges.len());
        for (e, o) in graph.edges.iter().zip(measurements.chunks_mut(7)) {
            e.measurement.write(o);
            for r in 0..6 {
                for c in 0..6 {
                    information.push(e.information[(r, c)]);
                }
            }
        }
        let mut fixed = graph.fixed.clone();
        fixed.sort_unstable();
        fixed.dedup();
        G2oGraph {
            kind: G2oKind::Se3,
            ids: (0..graph.poses.len() as i64).collect(),
            poses,
            edges: graph.edges.iter().map(|e| (e.i, e.j)).collect(),
            measurements,
            information,
            fixed,
            repaired: Vec::new(),
        }
    }
}
