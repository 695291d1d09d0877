//! The policy's networks as ONNX graphs (opset 17), built from their weights with ONNX's
//! own messages (prost types of the vendored onnx.proto). The actor maps an observation to
//! the deterministic action tanh(mu(s)) exactly as Act does (observation normalisation
//! first where the policy has it, the action clipped to [-1, 1]); the sampled actor adds a
//! noise input, tanh(mu + sigma * noise); the critic maps (observation, action) to Q, the
//! minimum over its networks, bounded where the critic is.
use std::collections::HashMap;

use prost::Message;

use super::onnx_pb as pb;
use crate::error::{Error, Result};

/// The operator set the graphs use (ONNX 1.12+, every current runtime).
pub const OPSET: i64 = 17;
/// IR version 8 goes with opset 17.
const IR_VERSION: i64 = 8;
const FLOAT: i32 = pb::tensor_proto::DataType::Float as i32;

/// A row-major float32 matrix (or vector: `rows` 1 for a bias).
#[derive(Debug, Clone)]
pub struct Matrix {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f32>,
}

/// One network's weights by name (`l0.weight` [out, in], `l0.bias` [out], ...).
pub type Named = HashMap<String, Matrix>;

/// What the graphs compute, besides the weights.
#[derive(Debug, Clone)]
pub struct Shape {
    pub obs: usize,
    pub act: usize,
    /// Hidden layer widths (the same for the actor and each Q network).
    pub hidden: Vec<usize>,
    /// The actor's log std bounds [min, max].
    pub log_std_bounds: [f64; 2],
    /// Q = bound tanh(q / bound) where the critic is bounded.
    pub q_bound: Option<f64>,
}

/// The observation normalisation (obs - mean) / std, per observation number.
#[derive(Debug, Clone)]
pub struct Norm {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// A graph under construction: nodes in order, constant tensors, fresh names.
struct Graph {
    nodes: Vec<pb::NodeProto>,
    initializers: Vec<pb::TensorProto>,
    next: usize,
}

fn dims_info(name: &str, dims: &[Option<i64>]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{Dimension, dimension::Value};
    let dim = dims
        .iter()
        .map(|d| Dimension {
            value: Some(match d {
                Some(n) => Value::DimValue(*n),
                None => Value::DimParam("batch".to_owned()),
            }),
            denotation: None,
        })
        .collect();
    pb::ValueInfoProto {
        name: Some(name.to_owned()),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: Some(FLOAT),
                shape: Some(pb::TensorShapeProto { dim }),
            })),
            denotation: None,
        }),
        ..Default::default()
    }
}

fn attr_int(name: &str, value: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: Some(name.to_owned()),
        r#type: Some(pb::attribute_proto::AttributeType::Int as i32),
        i: Some(value),
        ..Default::default()
    }
}

impl Graph {
    fn new() -> Self {
        Self { nodes: Vec::new(), initializers: Vec::new(), next: 0 }
    }

    fn fresh(&mut self, what: &str) -> String {
        self.next += 1;
        format!("{what}_{}", self.next)
    }

    fn constant(&mut self, name: &str, dims: &[i64], data: Vec<f32>) -> String {
        debug_assert_eq!(dims.iter().product::<i64>() as usize, data.len());
        self.initializers.push(pb::TensorProto {
            name: Some(name.to_owned()),
            dims: dims.to_vec(),
            data_type: Some(FLOAT),
            raw_data: Some(data.iter().flat_map(|v| v.to_le_bytes()).collect()),
            ..Default::default()
        });
        name.to_owned()
    }

    fn constant_i64(&mut self, name: &str, data: &[i64]) -> String {
        self.initializers.push(pb::TensorProto {
            name: Some(name.to_owned()),
            dims: vec![data.len() as i64],
            data_type: Some(pb::tensor_proto::DataType::Int64 as i32),
            int64_data: data.to_vec(),
            ..Default::default()
        });
        name.to_owned()
    }

    fn node(&mut self, op: &str, inputs: &[&str], attrs: Vec<pb::AttributeProto>) -> String {
        let out = self.fresh(&op.to_lowercase());
        self.node_named(op, inputs, attrs, &out);
        out
    }

    fn node_named(&mut self, op: &str, inputs: &[&str], attrs: Vec<pb::AttributeProto>, out: &str) {
        self.nodes.push(pb::NodeProto {
            input: inputs.iter().map(|s| (*s).to_owned()).collect(),
            output: vec![out.to_owned()],
            name: Some(format!("{op}_{}", self.nodes.len())),
            op_type: Some(op.to_owned()),
            attribute: attrs,
            ..Default::default()
        });
    }

    /// x @ W^T + b for `prefix` `l{i}` of `net`.
    fn dense(&mut self, net: &Named, prefix: &str, x: &str) -> Result<String> {
        let w = get(net, &format!("{prefix}.weight"))?;
        let b = get(net, &format!("{prefix}.bias"))?;
        let wn = self.constant(
            &format!("{prefix}.weight"),
            &[w.rows as i64, w.cols as i64],
            w.data.clone(),
        );
        let bn = self.constant(&format!("{prefix}.bias"), &[b.data.len() as i64], b.data.clone());
        Ok(self.node("Gemm", &[x, &wn, &bn], vec![attr_int("transB", 1)]))
    }

    /// ReLU layers `prefix l0..l{n-1}` then a linear last layer, from `x`.
    fn mlp(&mut self, net: &Named, prefix: &str, layers: usize, x: &str) -> Result<String> {
        let mut h = x.to_owned();
        for i in 0..layers {
            h = self.dense(net, &format!("{prefix}l{i}"), &h)?;
            if i + 1 < layers {
                h = self.node("Relu", &[&h], vec![]);
            }
        }
        Ok(h)
    }

    fn normalised(&mut self, norm: Option<&Norm>, obs: &str) -> String {
        let Some(norm) = norm else { return obs.to_owned() };
        let o = norm.mean.len() as i64;
        let mean = self.constant("obs_norm.mean", &[1, o], norm.mean.clone());
        let std = self.constant("obs_norm.std", &[1, o], norm.std.clone());
        let centred = self.node("Sub", &[obs, &mean], vec![]);
        self.node("Div", &[&centred, &std], vec![])
    }

    fn model(
        self,
        doc: &str,
        inputs: Vec<pb::ValueInfoProto>,
        outputs: Vec<pb::ValueInfoProto>,
    ) -> Vec<u8> {
        pb::ModelProto {
            ir_version: Some(IR_VERSION),
            opset_import: vec![pb::OperatorSetIdProto {
                domain: Some(String::new()),
                version: Some(OPSET),
            }],
            producer_name: Some("ciqld".to_owned()),
            producer_version: Some(crate::VERSION.to_owned()),
            doc_string: Some(doc.to_owned()),
            graph: Some(pb::GraphProto {
                node: self.nodes,
                name: Some("ciql".to_owned()),
                initializer: self.initializers,
                input: inputs,
                output: outputs,
                ..Default::default()
            }),
            ..Default::default()
        }
        .encode_to_vec()
    }
}

fn get<'a>(net: &'a Named, name: &str) -> Result<&'a Matrix> {
    net.get(name)
        .ok_or_else(|| Error::Internal(anyhow::anyhow!("the checkpoint's weights lack {name}")))
}

/// The actor's graph: `observation` [batch, obs] in, `action` [batch, act] out; with
/// `sampled`, a second input `noise` [batch, act] (standard normal) and the action
/// tanh(mu + sigma * noise) instead.
pub fn actor(shape: &Shape, actor: &Named, norm: Option<&Norm>, sampled: bool) -> Result<Vec<u8>> {
    let mut g = Graph::new();
    let x = g.normalised(norm, "observation");
    let out = g.mlp(actor, "", shape.hidden.len() + 1, &x)?;
    let a = shape.act as i64;
    let (axes, zero, half) =
        (g.constant_i64("axes", &[1]), g.constant_i64("zero", &[0]), g.constant_i64("half", &[a]));
    let mean = g.node("Slice", &[&out, &zero, &half, &axes], vec![]);
    let pre = if sampled {
        let full = g.constant_i64("full", &[2 * a]);
        let raw = g.node("Slice", &[&out, &half, &full, &axes], vec![]);
        let [lo, hi] = shape.log_std_bounds;
        let scale = g.constant("log_std_scale", &[1], vec![(0.5 * (hi - lo)) as f32]);
        let shift = g.constant("log_std_shift", &[1], vec![(0.5 * (hi + lo)) as f32]);
        let squashed = g.node("Tanh", &[&raw], vec![]);
        let scaled = g.node("Mul", &[&squashed, &scale], vec![]);
        let log_std = g.node("Add", &[&scaled, &shift], vec![]);
        let std = g.node("Exp", &[&log_std], vec![]);
        let spread = g.node("Mul", &[&std, "noise"], vec![]);
        g.node("Add", &[&mean, &spread], vec![])
    } else {
        mean
    };
    let tanh = g.node("Tanh", &[&pre], vec![]);
    let (low, high) = (g.constant("low", &[], vec![-1.0]), g.constant("high", &[], vec![1.0]));
    g.node_named("Clip", &[&tanh, &low, &high], vec![], "action");
    let (o, batch) = (shape.obs as i64, None);
    let mut inputs = vec![dims_info("observation", &[batch, Some(o)])];
    if sampled {
        inputs.push(dims_info("noise", &[batch, Some(a)]));
    }
    let doc = if sampled {
        "ciql actor: observation (and standard normal noise) in, tanh(mu + sigma noise) out"
    } else {
        "ciql actor: observation in, the deterministic action tanh(mu(s)) in [-1, 1] out"
    };
    Ok(g.model(doc, inputs, vec![dims_info("action", &[batch, Some(a)])]))
}

/// The critic's graph: `observation` [batch, obs] and `action` [batch, act] in, `q`
/// [batch, 1] out: each network relu(W_s s + b + W_a a) through its other layers, bounded
/// where the critic is, the minimum over the networks.
pub fn critic(shape: &Shape, critic: &Named, norm: Option<&Norm>, nets: usize) -> Result<Vec<u8>> {
    let mut g = Graph::new();
    let x = g.normalised(norm, "observation");
    let mut qs = Vec::new();
    for k in 1..=nets {
        let p = format!("q{k}.");
        let state = g.dense(critic, &format!("{p}l0"), &x)?;
        let wa = get(critic, &format!("{p}l0_action"))?;
        let wa_t: Vec<f32> = (0..wa.cols)
            .flat_map(|c| (0..wa.rows).map(move |r| (r, c)))
            .map(|(r, c)| wa.data[r * wa.cols + c])
            .collect();
        let wan = g.constant(&format!("{p}l0_action_t"), &[wa.cols as i64, wa.rows as i64], wa_t);
        let action = g.node("MatMul", &["action", &wan], vec![]);
        let sum = g.node("Add", &[&state, &action], vec![]);
        let h = g.node("Relu", &[&sum], vec![]);
        let mut q = g.mlp(critic, &format!("{p}rest."), shape.hidden.len(), &h)?;
        if let Some(b) = shape.q_bound {
            let bound = g.constant(&format!("{p}bound"), &[1], vec![b as f32]);
            let scaled = g.node("Div", &[&q, &bound], vec![]);
            let squashed = g.node("Tanh", &[&scaled], vec![]);
            q = g.node("Mul", &[&squashed, &bound], vec![]);
        }
        qs.push(q);
    }
    let refs: Vec<&str> = qs.iter().map(String::as_str).collect();
    g.node_named(if refs.len() == 1 { "Identity" } else { "Min" }, &refs, vec![], "q");
    let inputs = vec![
        dims_info("observation", &[None, Some(shape.obs as i64)]),
        dims_info("action", &[None, Some(shape.act as i64)]),
    ];
    Ok(g.model("ciql critic: Q(s, a)", inputs, vec![dims_info("q", &[None, Some(1)])]))
}
