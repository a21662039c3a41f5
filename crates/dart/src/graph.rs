//! Path queries on the agent's explored graph.

use std::collections::{HashMap, HashSet};
use std::hash::Hash;

/// Anything that can answer "which nodes do I pass through to get from
/// `from` to `to`" on the graph the agent has explored so far.
pub trait ExploredGraph<N> {
    /// Nodes after `from` up to and including `to`; `Some(vec![])` when
    /// `from == to`; `None` when `to` is unknown or unreachable.
    fn path(&self, from: &N, to: &N) -> Option<Vec<N>>;
}

/// Incremental all-pairs shortest paths, the DUET/GridMM `FloydGraph`:
/// edges are added as they are observed and [`update`](Self::update) relaxes
/// every pair through one node (the node just visited). It is not a full
/// Floyd–Warshall, and that is deliberate: paths (and their tie-breaks) must
/// be the ones the upstream agent would take.
#[derive(Debug, Clone)]
pub struct FloydGraph<N> {
    nodes: Vec<N>,
    index: HashMap<N, usize>,
    /// `dist[x][y]`, `INFINITY` when unknown (upstream sentinel 95959595).
    dist: Vec<Vec<f64>>,
    /// Intermediate node of the best x→y path, `None` for a direct edge.
    via: Vec<Vec<Option<usize>>>,
    visited: HashSet<N>,
}

impl<N> Default for FloydGraph<N> {
    fn default() -> Self {
        Self {
            nodes: Vec::new(),
            index: HashMap::new(),
            dist: Vec::new(),
            via: Vec::new(),
            visited: HashSet::new(),
        }
    }
}

impl<N: Clone + Eq + Hash> FloydGraph<N> {
    /// Empty graph.
    pub fn new() -> Self {
        Self::default()
    }

    fn intern(&mut self, n: &N) -> usize {
        if let Some(&i) = self.index.get(n) {
            return i;
        }
        let i = self.nodes.len();
        self.nodes.push(n.clone());
        self.index.insert(n.clone(), i);
        for row in &mut self.dist {
            row.push(f64::INFINITY);
        }
        for row in &mut self.via {
            row.push(None);
        }
        self.dist.push(vec![f64::INFINITY; i + 1]);
        self.via.push(vec![None; i + 1]);
        i
    }

    /// Undirected edge; keeps the shorter weight if one exists. A NaN or
    /// non-improving weight changes nothing. Nodes are numbered in first-seen
    /// order, which fixes the relaxation order (and so the tie-breaks).
    pub fn add_edge(&mut self, x: &N, y: &N, weight: f64) {
        if x == y {
            return;
        }
        let i = self.intern(x);
        let current = self
            .index
            .get(y)
            .map_or(f64::INFINITY, |&j| self.dist[i][j]);
        if weight.is_nan() || weight >= current {
            return;
        }
        let j = self.intern(y);
        self.dist[i][j] = weight;
        self.dist[j][i] = weight;
        self.via[i][j] = None;
        self.via[j][i] = None;
    }

    /// Relaxes every pair through `k` and marks `k` visited (upstream
    /// `graph.update(cur)` after adding the current node's edges).
    pub fn update(&mut self, k: &N) {
        self.visited.insert(k.clone());
        let Some(&k) = self.index.get(k) else { return };
        let n = self.nodes.len();
        for x in 0..n {
            if x == k {
                continue;
            }
            for y in 0..n {
                if x == y || y == k {
                    continue;
                }
                let through = self.dist[x][k] + self.dist[k][y];
                if through < self.dist[x][y] {
                    self.dist[x][y] = through;
                    self.dist[y][x] = through;
                    self.via[x][y] = Some(k);
                    self.via[y][x] = Some(k);
                }
            }
        }
    }

    /// Whether `update` was called for the node.
    pub fn visited(&self, n: &N) -> bool {
        self.visited.contains(n)
    }

    /// Whether the node has been seen in any edge.
    pub fn contains(&self, n: &N) -> bool {
        self.index.contains_key(n)
    }

    /// Nodes in first-seen order.
    pub fn nodes(&self) -> &[N] {
        &self.nodes
    }

    /// Shortest known distance, `Some(0)` for `x == y`, `None` if unknown.
    pub fn distance(&self, x: &N, y: &N) -> Option<f64> {
        if x == y {
            return Some(0.0);
        }
        let (&i, &j) = (self.index.get(x)?, self.index.get(y)?);
        let d = self.dist[i][j];
        d.is_finite().then_some(d)
    }

    fn path_idx(&self, i: usize, j: usize) -> Option<Vec<usize>> {
        if i == j {
            return Some(Vec::new());
        }
        if !self.dist[i][j].is_finite() {
            return None;
        }
        // Expand (x, y) segments left to right without recursion; a bound on
        // the work guards against a corrupted `via` table looping forever.
        let n = self.nodes.len();
        let mut out = Vec::new();
        let mut stack = vec![(i, j)];
        let mut budget = n * n + 1;
        while let Some((x, y)) = stack.pop() {
            budget = budget.checked_sub(1)?;
            match self.via[x][y] {
                None => out.push(y),
                Some(k) => {
                    stack.push((k, y));
                    stack.push((x, k));
                }
            }
        }
        Some(out)
    }
}

impl<N: Clone + Eq + Hash> ExploredGraph<N> for FloydGraph<N> {
    fn path(&self, from: &N, to: &N) -> Option<Vec<N>> {
        if from == to {
            return Some(Vec::new());
        }
        let (&i, &j) = (self.index.get(from)?, self.index.get(to)?);
        let idx = self.path_idx(i, j)?;
        Some(idx.into_iter().map(|k| self.nodes[k].clone()).collect())
    }
}
