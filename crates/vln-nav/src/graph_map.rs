//! The agent's explored graph (DUET/GridMM `GraphMap`): visited viewpoints, the candidates
//! observed from them and per-node step ids and stop scores; and the node embeddings a model
//! keeps of them ([`NodeEmbeds`]), apart, because each model of an ensemble keeps its own.

use candle_core::Tensor;
use dart::FloydGraph;
use std::collections::HashMap;

/// Node ids are viewpoint indices of the episode's scan.
pub type Node = usize;

/// One model's embeddings of the graph's nodes (upstream `GraphMap.node_embeds`): its
/// panorama outputs, so an ensemble keeps one of these per model over one shared graph.
#[derive(Default)]
pub struct NodeEmbeds {
    /// Sum of embeddings and count (visited nodes: rewritten each visit).
    embeds: HashMap<Node, (Tensor, usize)>,
}

impl NodeEmbeds {
    /// Upstream `update_node_embed`: `rewrite` replaces, otherwise a running mean.
    pub fn update_node_embed(
        &mut self,
        n: Node,
        embed: Tensor,
        rewrite: bool,
    ) -> candle_core::Result<()> {
        match self.embeds.get_mut(&n) {
            Some(e) if !rewrite => {
                e.0 = (&e.0 + &embed)?;
                e.1 += 1;
            }
            _ => {
                self.embeds.insert(n, (embed, 1));
            }
        }
        Ok(())
    }

    pub fn node_embed(&self, n: Node) -> candle_core::Result<Tensor> {
        let (sum, c) = &self.embeds[&n];
        sum.affine(1.0 / *c as f64, 0.0)
    }
}

pub struct GraphMap {
    /// Insertion order of `node_positions` (upstream dict order decides node order).
    order: Vec<Node>,
    positions: HashMap<Node, [f64; 3]>,
    pub graph: FloydGraph<Node>,
    pub step_ids: HashMap<Node, usize>,
    /// Stop probability (and REVERIE grounded object) recorded at each decision node, in
    /// first-visit order so ties go to the earliest node as upstream.
    stop_scores: Vec<(Node, f32, Option<String>)>,
    /// The best STOP probability of any decision so far (a node's revisit may lower its entry
    /// in `stop_scores`, never this) and that decision's index ([`crate::NavConfig::stop_patience`]).
    best_decision: (f32, usize),
    pub start: Node,
}

impl GraphMap {
    pub fn new(start: Node) -> Self {
        GraphMap {
            order: Vec::new(),
            positions: HashMap::new(),
            graph: FloydGraph::new(),
            step_ids: HashMap::new(),
            stop_scores: Vec::new(),
            best_decision: (f32::NEG_INFINITY, 0),
            start,
        }
    }

    fn set_position(&mut self, n: Node, p: [f64; 3]) {
        if self.positions.insert(n, p).is_none() {
            self.order.push(n);
        }
    }

    pub fn position(&self, n: Node) -> [f64; 3] {
        self.positions[&n]
    }

    /// Adds the current node and edges to its candidates, then relaxes paths through it.
    pub fn update_graph(&mut self, cur: Node, cur_pos: [f64; 3], cands: &[(Node, [f64; 3])]) {
        self.set_position(cur, cur_pos);
        for &(c, p) in cands {
            self.set_position(c, p);
            let d = ((p[0] - cur_pos[0]).powi(2)
                + (p[1] - cur_pos[1]).powi(2)
                + (p[2] - cur_pos[2]).powi(2))
            .sqrt();
            self.graph.add_edge(&cur, &c, d);
        }
        self.graph.update(&cur);
    }

    pub fn visited(&self, n: Node) -> bool {
        self.graph.visited(&n)
    }

    /// `(visited, unvisited)` in insertion order.
    pub fn split_nodes(&self) -> (Vec<Node>, Vec<Node>) {
        self.order.iter().partition(|&&n| self.visited(n))
    }

    /// Path `from → to` on the explored graph, without `from`.
    pub fn path(&self, from: Node, to: Node) -> Vec<Node> {
        use dart::ExploredGraph;
        self.graph.path(&from, &to).unwrap_or_else(|| vec![to])
    }

    pub fn distance(&self, a: Node, b: Node) -> f64 {
        self.graph.distance(&a, &b).unwrap_or(f64::INFINITY)
    }

    /// Records decision `t`'s stop probability `p` (and grounded object) at node `n`.
    pub fn record_stop(&mut self, n: Node, t: usize, p: f32, og: Option<String>) {
        if p > self.best_decision.0 {
            self.best_decision = (p, t);
        }
        if let Some(e) = self.stop_scores.iter_mut().find(|e| e.0 == n) {
            e.1 = p;
            e.2 = og;
        } else {
            self.stop_scores.push((n, p, og));
        }
    }

    /// The decision with the highest stop probability so far (the first on ties; 0 before any).
    pub fn best_stop_decision(&self) -> usize {
        self.best_decision.1
    }

    /// The object grounded at decision node `n` (REVERIE), as last recorded there.
    pub fn grounded_at(&self, n: Node) -> Option<String> {
        self.stop_scores
            .iter()
            .find(|e| e.0 == n)
            .and_then(|e| e.2.clone())
    }

    /// The decision node with the highest recorded stop probability (first on ties).
    pub fn best_stop(&self) -> Option<(Node, Option<String>)> {
        let mut best: Option<&(Node, f32, Option<String>)> = None;
        for e in &self.stop_scores {
            if best.is_none_or(|b| e.1 > b.1) {
                best = Some(e);
            }
        }
        best.map(|e| (e.0, e.2.clone()))
    }
}
