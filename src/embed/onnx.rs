//! Just enough of the ONNX protobuf to expose an intermediate tensor as the graph's output.
//!
//! Backbones shipped inside other models (the default DINOv2 sits under a saliency head)
//! only offer their features as an internal tensor. ONNX Runtime fetches graph outputs only,
//! so the model bytes are rewritten in memory: GraphProto.output (field 12) is replaced by
//! one ValueInfoProto naming the tensor, typed float, and the nodes that no longer feed an
//! output are dropped: ONNX Runtime runs every node of a graph, fed or not (the default
//! model's saliency head took about a quarter of each forward pass). Initializers stay
//! (ONNX Runtime removes the unused ones itself). Wire format: each field is a varint key
//! `(field << 3) | wire_type`, and length-delimited fields (type 2) carry a varint length.

/// A protobuf field: number, wire type, and its raw payload (value bytes for type 2).
struct Field<'a> {
    number: u64,
    wire: u8,
    /// The whole encoded field (key included), for copying verbatim.
    raw: &'a [u8],
    /// Payload of a length-delimited field.
    payload: &'a [u8],
}

fn varint(b: &[u8], pos: &mut usize) -> Option<u64> {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let byte = *b.get(*pos)?;
        *pos += 1;
        v |= u64::from(byte & 0x7f) << shift;
        if byte & 0x80 == 0 {
            return Some(v);
        }
    }
    None
}

fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn fields(b: &[u8]) -> Option<Vec<Field<'_>>> {
    let mut pos = 0;
    let mut out = Vec::new();
    while pos < b.len() {
        let start = pos;
        let key = varint(b, &mut pos)?;
        let (number, wire) = (key >> 3, (key & 7) as u8);
        let mut payload: &[u8] = &[];
        match wire {
            0 => {
                varint(b, &mut pos)?;
            }
            1 => pos += 8,
            2 => {
                let len = varint(b, &mut pos)? as usize;
                payload = b.get(pos..pos.checked_add(len)?)?;
                pos += len;
            }
            5 => pos += 4,
            _ => return None,
        }
        if pos > b.len() {
            return None;
        }
        out.push(Field {
            number,
            wire,
            raw: &b[start..pos],
            payload,
        });
    }
    Some(out)
}

fn put_bytes(out: &mut Vec<u8>, number: u64, payload: &[u8]) {
    put_varint(out, (number << 3) | 2);
    put_varint(out, payload.len() as u64);
    out.extend_from_slice(payload);
}

/// Names of the graph's outputs and of every node output (all tensors that can be fetched).
pub fn tensor_names(model: &[u8]) -> Option<(Vec<String>, Vec<String>)> {
    let graph = fields(model)?
        .into_iter()
        .find(|f| f.number == 7 && f.wire == 2)?;
    let mut outputs = Vec::new();
    let mut produced = Vec::new();
    for f in fields(graph.payload)? {
        match (f.number, f.wire) {
            (12, 2) => {
                if let Some(n) = fields(f.payload)?.into_iter().find(|g| g.number == 1) {
                    outputs.push(String::from_utf8_lossy(n.payload).into_owned());
                }
            }
            (1, 2) => {
                for g in fields(f.payload)? {
                    if g.number == 2 && g.wire == 2 {
                        produced.push(String::from_utf8_lossy(g.payload).into_owned());
                    }
                }
            }
            _ => {}
        }
    }
    Some((outputs, produced))
}

/// Whether a node of the model's graph (not of a subgraph) runs the operator `op` (of any
/// domain), e.g. `DequantizeLinear` in a statically quantized (QDQ) graph. False if the bytes
/// are not an ONNX model.
pub fn has_op(model: &[u8], op: &str) -> bool {
    let Some(graph) =
        fields(model).and_then(|f| f.into_iter().find(|f| f.number == 7 && f.wire == 2))
    else {
        return false;
    };
    fields(graph.payload).is_some_and(|gf| {
        gf.iter()
            .filter(|g| g.number == 1 && g.wire == 2)
            .any(|g| node_head(g.payload).is_some_and(|h| h.op == op.as_bytes()))
    })
}

/// The model with `tensor` as its only (float) graph output. None if the bytes are not an
/// ONNX model.
pub fn with_output(model: &[u8], tensor: &str) -> Option<Vec<u8>> {
    with_outputs(model, &[tensor])
}

/// A node's inputs and outputs, and whether it holds a subgraph (If, Loop, Scan: their
/// bodies may read any tensor of the outer graph without naming it as an input).
struct NodeIo {
    inputs: Vec<Vec<u8>>,
    outputs: Vec<Vec<u8>>,
    subgraph: bool,
}

fn node_io(node: &[u8]) -> Option<NodeIo> {
    let mut io = NodeIo {
        inputs: Vec::new(),
        outputs: Vec::new(),
        subgraph: false,
    };
    for f in fields(node)? {
        match (f.number, f.wire) {
            (1, 2) => io.inputs.push(f.payload.to_vec()),
            (2, 2) => io.outputs.push(f.payload.to_vec()),
            // AttributeProto.g (6) and .graphs (11)
            (5, 2) => {
                io.subgraph |= fields(f.payload)?
                    .iter()
                    .any(|a| a.wire == 2 && (a.number == 6 || a.number == 11));
            }
            _ => {}
        }
    }
    Some(io)
}

/// Which nodes (their inputs and outputs, `io`) feed `tensors`: all of them when one holds a
/// subgraph. Iterated to a fixed point, so node order does not matter.
fn live_nodes(io: &[NodeIo], tensors: &[&str]) -> Vec<bool> {
    if io.iter().any(|n| n.subgraph) {
        return vec![true; io.len()];
    }
    let mut needed: std::collections::HashSet<&[u8]> =
        tensors.iter().map(|t| t.as_bytes()).collect();
    let mut live = vec![false; io.len()];
    loop {
        let mut changed = false;
        for (i, n) in io.iter().enumerate().rev() {
            if !live[i] && n.outputs.iter().any(|o| needed.contains(o.as_slice())) {
                live[i] = true;
                changed = true;
                needed.extend(n.inputs.iter().map(|x| x.as_slice()));
            }
        }
        if !changed {
            return live;
        }
    }
}

/// The model with `tensors` as its (float) graph outputs, in that order, and without the
/// nodes that do not feed them. None if the bytes are not an ONNX model.
pub fn with_outputs(model: &[u8], tensors: &[&str]) -> Option<Vec<u8>> {
    rewrite(model, Some(tensors), false)?
}

/// [`with_outputs`] (when `outputs` is given) and [`with_static_dims`] in one pass over the
/// model, copying its bytes once (each alone copies them; the model is most of them, its
/// weights). None if the bytes are not an ONNX model; the bytes unchanged (borrowed) when
/// there is nothing to do.
pub fn with_outputs_and_static_dims<'a>(
    model: &'a [u8],
    outputs: Option<&[&str]>,
) -> Option<std::borrow::Cow<'a, [u8]>> {
    Some(match rewrite(model, outputs, true)? {
        Some(m) => std::borrow::Cow::Owned(m),
        None => std::borrow::Cow::Borrowed(model),
    })
}

/// The inputs and outputs of a graph's nodes (its fields `gf`), in order.
fn graph_io(gf: &[Field]) -> Option<Vec<NodeIo>> {
    gf.iter()
        .filter(|g| g.number == 1 && g.wire == 2)
        .map(|g| node_io(g.payload))
        .collect()
}

/// The model rewritten in one pass: with `outputs` as its graph outputs and only the nodes
/// that feed them (when given), and the nodes [`constant_dims`] finds replaced (when
/// `static_dims`). The graph is written straight into the new model (its length first), so
/// the bytes are copied once. None if the bytes are not an ONNX model; Some(None) when there
/// is nothing to change (no `outputs`, no node to replace).
fn rewrite(model: &[u8], outputs: Option<&[&str]>, static_dims: bool) -> Option<Option<Vec<u8>>> {
    let top = fields(model)?;
    top.iter().find(|f| f.number == 7 && f.wire == 2)?;
    let mut out = Vec::with_capacity(model.len() + 256);
    for f in &top {
        if f.number != 7 || f.wire != 2 {
            out.extend_from_slice(f.raw);
            continue;
        }
        let gf = fields(f.payload)?;
        let io = graph_io(&gf)?;
        let live = match outputs {
            Some(t) => live_nodes(&io, t),
            None => vec![true; io.len()],
        };
        // A graph the analysis cannot read gets no constants (its outputs are still set).
        let replaced = if static_dims {
            constant_dims(&gf, &io).unwrap_or_else(|| vec![None; io.len()])
        } else {
            vec![None; io.len()]
        };
        if outputs.is_none() && replaced.iter().all(Option::is_none) {
            return Some(None);
        }
        let mut new_outputs = Vec::new();
        for tensor in outputs.unwrap_or_default() {
            // TypeProto.Tensor { elem_type (1) = FLOAT (1) }
            let tensor_type = [0x08, 0x01];
            let mut type_proto = Vec::new();
            put_bytes(&mut type_proto, 1, &tensor_type);
            let mut value_info = Vec::new();
            put_bytes(&mut value_info, 1, tensor.as_bytes());
            put_bytes(&mut value_info, 2, &type_proto);
            put_bytes(&mut new_outputs, 12, &value_info);
        }
        // The graph's fields as they will be written: kept verbatim, replaced, or left out.
        let mut node = 0;
        let mut pieces: Vec<std::borrow::Cow<[u8]>> = Vec::with_capacity(gf.len() + 1);
        for g in &gf {
            match (g.number, g.wire) {
                (12, _) if outputs.is_some() => {}
                (1, 2) => {
                    let i = node;
                    node += 1;
                    if !live[i] {
                        continue;
                    }
                    match &replaced[i] {
                        Some(n) => {
                            let mut b = Vec::with_capacity(n.len() + 8);
                            put_bytes(&mut b, 1, n);
                            pieces.push(b.into());
                        }
                        None => pieces.push(g.raw.into()),
                    }
                }
                _ => pieces.push(g.raw.into()),
            }
        }
        pieces.push(new_outputs.into());
        put_varint(&mut out, (7 << 3) | 2);
        put_varint(&mut out, pieces.iter().map(|p| p.len() as u64).sum());
        for p in &pieces {
            out.extend_from_slice(p);
        }
    }
    Some(Some(out))
}

/// An int64 tensor: its dims and values.
type Int64s = (Vec<u64>, Vec<i64>);

/// The int64 values of a TensorProto that holds only int64s (`raw_data` or `int64_data`),
/// with its dims; None for any other tensor.
fn int64_tensor(t: &[u8]) -> Option<Int64s> {
    let (mut dims, mut values, mut int64) = (Vec::new(), Vec::new(), false);
    for f in fields(t)? {
        match (f.number, f.wire) {
            (1, 0) => dims.push(value(&f)?),
            (1, 2) => dims.extend(packed_varints(f.payload)?),
            (2, 0) => int64 = value(&f)? == 7,
            (7, 0) => values.push(value(&f)? as i64),
            (7, 2) => values.extend(packed_varints(f.payload)?.into_iter().map(|v| v as i64)),
            (9, 2) => values.extend(
                f.payload
                    .chunks_exact(8)
                    .map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes"))),
            ),
            _ => {}
        }
    }
    let count = dims.iter().try_fold(1u64, |a, &d| a.checked_mul(d))?;
    (int64 && values.len() as u64 == count).then_some((dims, values))
}

/// The value of a varint field (wire type 0).
fn value(f: &Field) -> Option<u64> {
    let mut pos = 0;
    varint(f.raw, &mut pos)?;
    varint(f.raw, &mut pos)
}

fn packed_varints(b: &[u8]) -> Option<Vec<u64>> {
    let (mut pos, mut out) = (0, Vec::new());
    while pos < b.len() {
        out.push(varint(b, &mut pos)?);
    }
    Some(out)
}

/// A TensorProto { dims, data_type INT64, raw_data }.
fn put_int64_tensor(dims: &[u64], values: &[i64]) -> Vec<u8> {
    let mut t = Vec::new();
    for &d in dims {
        put_varint(&mut t, 1 << 3);
        put_varint(&mut t, d);
    }
    put_varint(&mut t, 2 << 3);
    put_varint(&mut t, 7);
    let raw: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    put_bytes(&mut t, 9, &raw);
    t
}

/// A node's op type, domain, name and whether it has attributes, beside its inputs/outputs.
struct NodeHead<'a> {
    op: &'a [u8],
    domain: &'a [u8],
    name: &'a [u8],
    attributes: Vec<&'a [u8]>,
}

fn node_head(node: &[u8]) -> Option<NodeHead<'_>> {
    let mut h = NodeHead {
        op: b"",
        domain: b"",
        name: b"",
        attributes: Vec::new(),
    };
    for f in fields(node)? {
        match (f.number, f.wire) {
            (3, 2) => h.name = f.payload,
            (4, 2) => h.op = f.payload,
            (5, 2) => h.attributes.push(f.payload),
            (7, 2) => h.domain = f.payload,
            _ => {}
        }
    }
    Some(h)
}

/// The dims of a graph input's ValueInfoProto: Some(size) where fixed, None where symbolic
/// or unknown; None overall when it is not a tensor with a shape.
fn input_dims(value_info: &[u8]) -> Option<(Vec<u8>, Vec<Option<u64>>)> {
    let vi = fields(value_info)?;
    let name = vi
        .iter()
        .find(|f| f.number == 1 && f.wire == 2)?
        .payload
        .to_vec();
    let type_proto = vi.iter().find(|f| f.number == 2 && f.wire == 2)?.payload;
    let tensor = fields(type_proto)?
        .into_iter()
        .find(|f| f.number == 1 && f.wire == 2)?
        .payload;
    let shape = fields(tensor)?
        .into_iter()
        .find(|f| f.number == 2 && f.wire == 2)?
        .payload;
    let mut dims = Vec::new();
    for d in fields(shape)?.into_iter().filter(|f| f.number == 1) {
        let value = fields(d.payload)?
            .into_iter()
            .find(|f| f.number == 1 && f.wire == 0)
            .and_then(|f| value(&f))
            .filter(|&v| v > 0);
        dims.push(value);
    }
    Some((name, dims))
}

/// An AttributeProto's fields when its name (field 1) is `name`.
fn attribute_named<'a>(attribute: &'a [u8], name: &[u8]) -> Option<Vec<Field<'a>>> {
    let f = fields(attribute)?;
    f.iter()
        .any(|x| x.number == 1 && x.wire == 2 && x.payload == name)
        .then_some(f)
}

/// The model with every `Gather` of a graph input's `Shape` at constant indices that name
/// fixed dims of that input replaced by a `Constant` node of those sizes (same output, same
/// name). ONNX Runtime refuses inputs whose fixed dims differ from the declared ones, so the
/// value is the one the nodes would compute on every run; with it constant, ONNX Runtime's
/// constant folding evaluates what follows from it once, at load. In the shipped DINOv2 that
/// is the position embedding, resized from 37 x 37 to the input's 16 x 16 patches with a
/// bicubic `Resize` on every run (about 20 ms of a one-image forward pass on two cores): its
/// outputs are bit for bit the same. None when there is nothing to replace (or the bytes are
/// not an ONNX model).
pub fn with_static_dims(model: &[u8]) -> Option<Vec<u8>> {
    match with_outputs_and_static_dims(model, None)? {
        std::borrow::Cow::Owned(m) => Some(m),
        std::borrow::Cow::Borrowed(_) => None,
    }
}

/// For each node of a graph (its fields `gf`, its nodes' `io`): the `Constant` node that
/// replaces it when it is a `Gather` of a graph input's `Shape` at constant indices naming
/// fixed dims (see [`with_static_dims`]), else None. None overall if the graph cannot be
/// read. (Long: one walk of the graph's protobuf fields, its steps share the parsed state.)
fn constant_dims(gf: &[Field], io: &[NodeIo]) -> Option<Vec<Option<Vec<u8>>>> {
    // Initializers by name, read once: index constants, and inputs they back.
    let initializers: Vec<(&[u8], &[u8])> = gf
        .iter()
        .filter(|g| g.number == 5 && g.wire == 2)
        .filter_map(|g| {
            let name = fields(g.payload)?
                .into_iter()
                .find(|f| f.number == 8 && f.wire == 2)?;
            Some((name.payload, g.payload))
        })
        .collect();
    // Graph inputs with their dims; an input that is also an initializer may be given any
    // value of the initializer's shape, so it is left alone.
    let inputs: Vec<(Vec<u8>, Vec<Option<u64>>)> = gf
        .iter()
        .filter(|g| g.number == 11 && g.wire == 2)
        .filter_map(|g| input_dims(g.payload))
        .filter(|(name, _)| !initializers.iter().any(|(n, _)| *n == name.as_slice()))
        .collect();
    let nodes: Vec<&[u8]> = gf
        .iter()
        .filter(|g| g.number == 1 && g.wire == 2)
        .map(|g| g.payload)
        .collect();
    let heads: Vec<NodeHead> = nodes.iter().map(|n| node_head(n)).collect::<Option<_>>()?;
    let standard = |h: &NodeHead| h.domain.is_empty() || h.domain == b"ai.onnx";
    let producer = |t: &[u8]| io.iter().position(|n| n.outputs.iter().any(|o| o == t));
    // int64 constants by tensor name: Constant nodes' `value` and initializers.
    let constant = |t: &[u8]| -> Option<Int64s> {
        if let Some(i) = producer(t) {
            let h = &heads[i];
            if h.op != b"Constant" || !standard(h) || h.attributes.len() != 1 {
                return None;
            }
            let a = attribute_named(h.attributes[0], b"value")?;
            let t = a.iter().find(|f| f.number == 5 && f.wire == 2)?;
            return int64_tensor(t.payload);
        }
        let (_, tensor) = initializers.iter().find(|(n, _)| *n == t)?;
        int64_tensor(tensor)
    };
    let mut replaced: Vec<Option<Vec<u8>>> = vec![None; nodes.len()];
    for (i, h) in heads.iter().enumerate() {
        let n = &io[i];
        if h.op != b"Gather" || !standard(h) || n.inputs.len() != 2 || n.outputs.len() != 1 {
            continue;
        }
        // Only the default axis 0 (the only one a 1-D shape has) and no other attribute.
        let axis_zero = h.attributes.iter().all(|a| {
            attribute_named(a, b"axis").is_some_and(|f| {
                let axis = f.iter().find(|x| x.number == 3 && x.wire == 0);
                axis.and_then(value).unwrap_or(0) == 0
            })
        });
        let Some(s) = producer(&n.inputs[0]) else {
            continue;
        };
        // A Shape without start/end attributes, of a graph input.
        if !axis_zero || heads[s].op != b"Shape" || !standard(&heads[s]) {
            continue;
        }
        if !heads[s].attributes.is_empty() || io[s].inputs.len() != 1 {
            continue;
        }
        let Some((_, dims)) = inputs.iter().find(|(name, _)| *name == io[s].inputs[0]) else {
            continue;
        };
        let Some((index_dims, indices)) = constant(&n.inputs[1]) else {
            continue;
        };
        let rank = dims.len() as i64;
        let sizes: Option<Vec<i64>> = indices
            .iter()
            .map(|&k| {
                let k = if k < 0 { k + rank } else { k };
                let d = dims.get(usize::try_from(k).ok()?).copied().flatten()?;
                i64::try_from(d).ok()
            })
            .collect();
        let Some(sizes) = sizes else {
            continue;
        };
        // NodeProto { output, name, op_type "Constant", attribute { name "value", t, type TENSOR } }
        let mut attribute = Vec::new();
        put_bytes(&mut attribute, 1, b"value");
        put_bytes(&mut attribute, 5, &put_int64_tensor(&index_dims, &sizes));
        put_varint(&mut attribute, 20 << 3);
        put_varint(&mut attribute, 4);
        let mut node = Vec::new();
        put_bytes(&mut node, 2, &n.outputs[0]);
        put_bytes(&mut node, 3, h.name);
        put_bytes(&mut node, 4, b"Constant");
        put_bytes(&mut node, 5, &attribute);
        replaced[i] = Some(node);
    }
    Some(replaced)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varints_round_trip() {
        for v in [0u64, 1, 127, 128, 300, 1 << 35, u64::MAX] {
            let mut b = Vec::new();
            put_varint(&mut b, v);
            let mut pos = 0;
            assert_eq!(varint(&b, &mut pos), Some(v));
            assert_eq!(pos, b.len());
        }
    }

    #[test]
    fn rewrites_graph_outputs() {
        // ModelProto { ir_version(1)=7, graph(7) { node(1){output(2)="a"}, output(12){name="y"} } }
        let mut node = Vec::new();
        put_bytes(&mut node, 2, b"a");
        let mut vi = Vec::new();
        put_bytes(&mut vi, 1, b"y");
        let mut graph = Vec::new();
        put_bytes(&mut graph, 1, &node);
        put_bytes(&mut graph, 12, &vi);
        let mut model = vec![0x08, 0x07];
        put_bytes(&mut model, 7, &graph);
        assert_eq!(
            tensor_names(&model),
            Some((vec!["y".to_string()], vec!["a".to_string()]))
        );
        let m2 = with_output(&model, "a").unwrap();
        assert_eq!(
            tensor_names(&m2),
            Some((vec!["a".to_string()], vec!["a".to_string()]))
        );
        assert_eq!(&m2[..2], &[0x08, 0x07]);
        assert!(with_output(b"\xff\xff\xff", "a").is_none());
    }

    fn node(inputs: &[&str], outputs: &[&str], subgraph: bool) -> Vec<u8> {
        let mut n = Vec::new();
        for i in inputs {
            put_bytes(&mut n, 1, i.as_bytes());
        }
        for o in outputs {
            put_bytes(&mut n, 2, o.as_bytes());
        }
        if subgraph {
            // AttributeProto { name(1)="body", g(6)={} }
            let mut a = Vec::new();
            put_bytes(&mut a, 1, b"body");
            put_bytes(&mut a, 6, &[]);
            put_bytes(&mut n, 5, &a);
        }
        n
    }

    fn model(nodes: &[Vec<u8>]) -> Vec<u8> {
        let mut graph = Vec::new();
        for n in nodes {
            put_bytes(&mut graph, 1, n);
        }
        let mut vi = Vec::new();
        put_bytes(&mut vi, 1, b"head");
        put_bytes(&mut graph, 12, &vi);
        let mut m = vec![0x08, 0x07];
        put_bytes(&mut m, 7, &graph);
        m
    }

    #[test]
    fn drops_the_nodes_that_do_not_feed_the_outputs() {
        // x -> a -> b (wanted) and a -> head (the old output), listed out of order.
        let nodes = [
            node(&["a"], &["head"], false),
            node(&["a", "w"], &["b"], false),
            node(&["x"], &["a"], false),
        ];
        let m = with_output(&model(&nodes), "b").unwrap();
        let (outputs, produced) = tensor_names(&m).unwrap();
        assert_eq!(outputs, ["b"]);
        assert_eq!(produced, ["b", "a"], "live nodes kept in their order");
        // Both outputs: nothing dropped.
        let m = with_outputs(&model(&nodes), &["b", "head"]).unwrap();
        assert_eq!(tensor_names(&m).unwrap().1, ["head", "b", "a"]);
        // A node with a subgraph may read any tensor: nothing is dropped.
        let mut with_sub = nodes.to_vec();
        with_sub.push(node(&["b"], &["c"], true));
        let m = with_output(&model(&with_sub), "b").unwrap();
        assert_eq!(tensor_names(&m).unwrap().1, ["head", "b", "a", "c"]);
    }

    #[test]
    fn finds_an_operator_among_the_graphs_nodes() {
        let m = model(&[
            op_node("MatMul", &["x", "w"], &["y"], &[]),
            op_node("DequantizeLinear", &["q", "s"], &["w"], &[]),
        ]);
        assert!(has_op(&m, "DequantizeLinear"));
        assert!(has_op(&m, "MatMul"));
        assert!(!has_op(&m, "QuantizeLinear"), "a name is matched whole");
        assert!(!has_op(&model(&[node(&["x"], &["a"], false)]), "MatMul"));
        assert!(!has_op(b"not a model", "MatMul"));
    }

    /// A NodeProto of `op` with inputs, outputs and raw AttributeProtos.
    fn op_node(op: &str, inputs: &[&str], outputs: &[&str], attributes: &[Vec<u8>]) -> Vec<u8> {
        let mut n = node(inputs, outputs, false);
        put_bytes(&mut n, 3, format!("{op}_{}", outputs[0]).as_bytes());
        put_bytes(&mut n, 4, op.as_bytes());
        for a in attributes {
            put_bytes(&mut n, 5, a);
        }
        n
    }

    fn int_attribute(name: &str, v: u64) -> Vec<u8> {
        let mut a = Vec::new();
        put_bytes(&mut a, 1, name.as_bytes());
        put_varint(&mut a, 3 << 3);
        put_varint(&mut a, v);
        a
    }

    fn value_attribute(dims: &[u64], values: &[i64]) -> Vec<u8> {
        let mut a = Vec::new();
        put_bytes(&mut a, 1, b"value");
        put_bytes(&mut a, 5, &put_int64_tensor(dims, values));
        a
    }

    /// ValueInfoProto of a float tensor whose dims are sizes (Some) or symbols (None).
    fn input(name: &str, dims: &[Option<u64>]) -> Vec<u8> {
        let mut shape = Vec::new();
        for d in dims {
            let mut dim = Vec::new();
            match d {
                Some(v) => {
                    put_varint(&mut dim, 1 << 3);
                    put_varint(&mut dim, *v);
                }
                None => put_bytes(&mut dim, 2, b"N"),
            }
            put_bytes(&mut shape, 1, &dim);
        }
        let mut tensor = vec![0x08, 0x01];
        put_bytes(&mut tensor, 2, &shape);
        let mut type_proto = Vec::new();
        put_bytes(&mut type_proto, 1, &tensor);
        let mut vi = Vec::new();
        put_bytes(&mut vi, 1, name.as_bytes());
        put_bytes(&mut vi, 2, &type_proto);
        vi
    }

    /// Each node's (op type, first output, int64 `value` if a Constant).
    fn listing(model: &[u8]) -> Vec<(String, String, Option<Int64s>)> {
        let graph = fields(model)
            .unwrap()
            .into_iter()
            .find(|f| f.number == 7)
            .unwrap();
        fields(graph.payload)
            .unwrap()
            .into_iter()
            .filter(|g| g.number == 1)
            .map(|g| {
                let h = node_head(g.payload).unwrap();
                let io = node_io(g.payload).unwrap();
                let value = h.attributes.first().and_then(|a| {
                    let t = fields(a)?.into_iter().find(|f| f.number == 5)?;
                    int64_tensor(t.payload)
                });
                (
                    String::from_utf8_lossy(h.op).into_owned(),
                    String::from_utf8_lossy(&io.outputs[0]).into_owned(),
                    value.filter(|_| h.op == b"Constant"),
                )
            })
            .collect()
    }

    #[test]
    fn fixed_input_sizes_become_constants() {
        // x [N, 3, 224, N'], w an initializer that is also an input [N, 5].
        let mut index_init = put_int64_tensor(&[], &[1]);
        put_bytes(&mut index_init, 8, b"one");
        let mut w_init = put_int64_tensor(&[1, 5], &[0; 5]);
        put_bytes(&mut w_init, 8, b"w");
        let nodes = [
            op_node("Shape", &["x"], &["s"], &[]),
            op_node("Constant", &[], &["i2"], &[value_attribute(&[], &[2])]),
            op_node("Constant", &[], &["i0"], &[value_attribute(&[], &[0])]),
            op_node("Constant", &[], &["i3"], &[value_attribute(&[], &[3])]),
            op_node(
                "Constant",
                &[],
                &["neg"],
                &[value_attribute(&[2], &[-2, 1])],
            ),
            op_node("Gather", &["s", "i2"], &["h"], &[]),
            op_node("Gather", &["s", "i0"], &["batch"], &[]),
            op_node("Gather", &["s", "i3"], &["width"], &[]),
            op_node(
                "Gather",
                &["s", "neg"],
                &["hc"],
                &[int_attribute("axis", 0)],
            ),
            op_node("Gather", &["s", "one"], &["c"], &[]),
            op_node(
                "Gather",
                &["s", "i2"],
                &["axis1"],
                &[int_attribute("axis", 1)],
            ),
            op_node("Shape", &["x"], &["tail"], &[int_attribute("start", 2)]),
            op_node("Gather", &["tail", "i0"], &["from_tail"], &[]),
            op_node("Shape", &["w"], &["ws"], &[]),
            op_node("Gather", &["ws", "one"], &["wc"], &[]),
        ];
        let mut graph = Vec::new();
        for n in &nodes {
            put_bytes(&mut graph, 1, n);
        }
        put_bytes(&mut graph, 5, &index_init);
        put_bytes(&mut graph, 5, &w_init);
        put_bytes(
            &mut graph,
            11,
            &input("x", &[None, Some(3), Some(224), None]),
        );
        put_bytes(&mut graph, 11, &input("w", &[Some(1), Some(5)]));
        let mut vi = Vec::new();
        put_bytes(&mut vi, 1, b"h");
        put_bytes(&mut graph, 12, &vi);
        let mut m = vec![0x08, 0x07];
        put_bytes(&mut m, 7, &graph);

        let before = listing(&m);
        let after = listing(&with_static_dims(&m).expect("something to replace"));
        assert_eq!(before.len(), after.len());
        let changed: Vec<_> = before
            .iter()
            .zip(&after)
            .filter(|(b, a)| b != a)
            .map(|(_, a)| (a.1.as_str(), a.0.as_str(), a.2.clone().unwrap()))
            .collect();
        assert_eq!(
            changed,
            [
                ("h", "Constant", (vec![], vec![224])),
                ("hc", "Constant", (vec![2], vec![224, 3])),
                ("c", "Constant", (vec![], vec![3])),
            ],
            "the symbolic sizes, another axis, a Shape with a start and an overridable input stay"
        );
        // The rest of the model is left as it was.
        assert_eq!(&with_static_dims(&m).unwrap()[..2], &[0x08, 0x07]);
        // One pass with new outputs: the bytes of the two passes; the nodes that feed
        // neither output are gone (Gathers of them replaced or not).
        for outputs in [&["h", "c"][..], &["batch"][..], &["wc"][..]] {
            let two = with_outputs(&m, outputs).unwrap();
            let two = with_static_dims(&two).unwrap_or(two);
            let once = with_outputs_and_static_dims(&m, Some(outputs)).unwrap();
            assert_eq!(once.as_ref(), two.as_slice(), "{outputs:?}");
            assert!(listing(&once).len() < nodes.len(), "{outputs:?}");
        }
        let m2 = with_static_dims(&m).unwrap();
        assert!(matches!(
            with_outputs_and_static_dims(&m2, None).unwrap(),
            std::borrow::Cow::Borrowed(_)
        ));
        assert!(with_outputs_and_static_dims(b"\xff\xff\xff", None).is_none());
        // Nothing to replace: None.
        assert!(with_static_dims(&model(&[node(&["x"], &["head"], false)])).is_none());
        assert!(with_static_dims(b"\xff\xff\xff").is_none());
    }
}
