//! A policy file as an ONNX model, for deployment outside hdca-farm (onnxruntime, a robot's
//! controller): one graph from observations to actions, in float64 so that it computes what
//! [`crate::PolicySpec::act`] computes.
//!
//! The graph: `obs` [batch, obs_dim] → (obs − mean) / std when the policy normalises → per layer
//! x·Wᵀ (+ b), with tanh between layers → min(max(·, low), high) → `action` [batch, act_dim].
//! Clipping is Min and Max against per-dimension bound vectors, not Clip, whose bounds are scalars.
//!
//! The protobuf is written here (a few messages of onnx.proto, IR version 8, opset 13) rather
//! than through a code generator: the model is small and fixed in shape, and this keeps protoc
//! and the ONNX schema out of the build.

use crate::PolicyFile;

/// The ONNX IR version written (ONNX 1.10 and later read it).
pub const IR_VERSION: u64 = 8;
/// The default-domain operator set used (Sub, Div, MatMul, Add, Tanh, Min, Max).
pub const OPSET: u64 = 13;
/// TensorProto.DataType DOUBLE.
const DOUBLE: u64 = 11;

/// The ONNX model of `doc`: input `obs`, output `action`, both float64 with a free batch size.
pub fn to_onnx(doc: &PolicyFile) -> Vec<u8> {
    let mut g = Graph::default();
    let mut x = "obs".to_string();
    if let Some(n) = &doc.obs_norm {
        g.constant("obs_mean", &[n.mean.len()], &n.mean);
        g.constant("obs_std", &[n.std.len()], &n.std);
        g.node("Sub", &[&x, "obs_mean"], "obs_centred");
        g.node("Div", &["obs_centred", "obs_std"], "z");
        x = "z".into();
    }
    for (i, layer) in doc.layers.iter().enumerate() {
        let (rows, cols) = (layer.weight.len(), layer.weight.first().map_or(0, Vec::len));
        // MatMul multiplies x [batch, cols] by Wᵀ [cols, rows].
        let wt: Vec<f64> = (0..cols).flat_map(|c| layer.weight.iter().map(move |row| row[c])).collect();
        let (w, xw) = (format!("layer{i}_weight_t"), format!("layer{i}_xw"));
        g.constant(&w, &[cols, rows], &wt);
        g.node("MatMul", &[&x, &w], &xw);
        x = xw;
        if let Some(b) = &layer.bias {
            let (bias, out) = (format!("layer{i}_bias"), format!("layer{i}_out"));
            g.constant(&bias, &[b.len()], b);
            g.node("Add", &[&x, &bias], &out);
            x = out;
        }
        if i + 1 < doc.layers.len() {
            let h = format!("layer{i}_tanh");
            g.node("Tanh", &[&x], &h);
            x = h;
        }
    }
    g.constant("action_low", &[doc.action_low.len()], &doc.action_low);
    g.constant("action_high", &[doc.action_high.len()], &doc.action_high);
    g.node("Max", &[&x, "action_low"], "above_low");
    g.node("Min", &["above_low", "action_high"], "action");

    let mut graph = Vec::new();
    for n in &g.nodes {
        bytes(&mut graph, 1, n);
    }
    string(&mut graph, 2, &format!("hdca-farm {} policy", doc.task));
    for t in &g.initializers {
        bytes(&mut graph, 5, t);
    }
    bytes(&mut graph, 11, &value_info("obs", doc.obs_dim));
    bytes(&mut graph, 12, &value_info("action", doc.act_dim));

    let mut model = Vec::new();
    varint_field(&mut model, 1, IR_VERSION);
    string(&mut model, 2, "hdca-farm");
    string(&mut model, 3, env!("CARGO_PKG_VERSION"));
    string(
        &mut model,
        6,
        &format!(
            "{} policy for {} ({} observations, {} actions): obs -> action, float64, actions clipped to the bounds",
            arch_name(doc),
            doc.task,
            doc.obs_dim,
            doc.act_dim
        ),
    );
    bytes(&mut model, 7, &graph);
    let mut opset = Vec::new();
    string(&mut opset, 1, "");
    varint_field(&mut opset, 2, OPSET);
    bytes(&mut model, 8, &opset);
    let mut meta = Vec::new();
    string(&mut meta, 1, "task");
    string(&mut meta, 2, &doc.task);
    bytes(&mut model, 14, &meta);
    model
}

fn arch_name(doc: &PolicyFile) -> &'static str {
    match doc.architecture {
        crate::Architecture::Linear { .. } => "linear",
        crate::Architecture::Mlp { .. } => "mlp",
    }
}

/// Nodes and initializers, each an encoded message.
#[derive(Default)]
struct Graph {
    nodes: Vec<Vec<u8>>,
    initializers: Vec<Vec<u8>>,
}

impl Graph {
    /// A float64 initializer (TensorProto with raw little-endian data).
    fn constant(&mut self, name: &str, dims: &[usize], values: &[f64]) {
        let mut t = Vec::new();
        for &d in dims {
            varint_field(&mut t, 1, d as u64);
        }
        varint_field(&mut t, 2, DOUBLE);
        string(&mut t, 8, name);
        let raw: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        bytes(&mut t, 9, &raw);
        self.initializers.push(t);
    }

    /// A node of the default domain, named after its output.
    fn node(&mut self, op: &str, inputs: &[&str], output: &str) {
        let mut n = Vec::new();
        for i in inputs {
            string(&mut n, 1, i);
        }
        string(&mut n, 2, output);
        string(&mut n, 3, output);
        string(&mut n, 4, op);
        self.nodes.push(n);
    }
}

/// A float64 [batch, width] ValueInfoProto.
fn value_info(name: &str, width: usize) -> Vec<u8> {
    let mut batch = Vec::new();
    string(&mut batch, 2, "batch");
    let mut cols = Vec::new();
    varint_field(&mut cols, 1, width as u64);
    let mut shape = Vec::new();
    bytes(&mut shape, 1, &batch);
    bytes(&mut shape, 1, &cols);
    let mut tensor = Vec::new();
    varint_field(&mut tensor, 1, DOUBLE);
    bytes(&mut tensor, 2, &shape);
    let mut ty = Vec::new();
    bytes(&mut ty, 1, &tensor);
    let mut v = Vec::new();
    string(&mut v, 1, name);
    bytes(&mut v, 2, &ty);
    v
}

// Protobuf wire format: a key (field << 3 | wire type) then a varint (type 0) or a
// length-delimited payload (type 2).
fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn varint_field(out: &mut Vec<u8>, field: u64, v: u64) {
    varint(out, field << 3);
    varint(out, v);
}

fn bytes(out: &mut Vec<u8>, field: u64, payload: &[u8]) {
    varint(out, (field << 3) | 2);
    varint(out, payload.len() as u64);
    out.extend_from_slice(payload);
}

fn string(out: &mut Vec<u8>, field: u64, s: &str) {
    bytes(out, field, s.as_bytes());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varints_are_little_endian_base_128() {
        let enc = |v| {
            let mut o = Vec::new();
            varint(&mut o, v);
            o
        };
        assert_eq!(enc(0), [0]);
        assert_eq!(enc(1), [1]);
        assert_eq!(enc(127), [127]);
        assert_eq!(enc(300), [0xAC, 0x02]);
        assert_eq!(enc(u64::MAX).len(), 10);
    }

    #[test]
    fn a_string_field_is_key_length_bytes() {
        let mut o = Vec::new();
        string(&mut o, 4, "Add");
        assert_eq!(o, [4 << 3 | 2, 3, b'A', b'd', b'd']);
    }
}
