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

/// Which of `nodes` (NodeProto payloads) feed `tensors`: all of them when one holds a
/// subgraph. Iterated to a fixed point, so node order does not matter.
fn live_nodes(nodes: &[&[u8]], tensors: &[&str]) -> Option<Vec<bool>> {
    let io: Vec<NodeIo> = nodes.iter().map(|n| node_io(n)).collect::<Option<_>>()?;
    if io.iter().any(|n| n.subgraph) {
        return Some(vec![true; nodes.len()]);
    }
    let mut needed: std::collections::HashSet<&[u8]> =
        tensors.iter().map(|t| t.as_bytes()).collect();
    let mut live = vec![false; nodes.len()];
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
            return Some(live);
        }
    }
}

/// The model with `tensors` as its (float) graph outputs, in that order, and without the
/// nodes that do not feed them. None if the bytes are not an ONNX model.
pub fn with_outputs(model: &[u8], tensors: &[&str]) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(model.len() + 64);
    for f in fields(model)? {
        if f.number != 7 || f.wire != 2 {
            out.extend_from_slice(f.raw);
            continue;
        }
        let gf = fields(f.payload)?;
        let nodes: Vec<&[u8]> = gf
            .iter()
            .filter(|g| g.number == 1 && g.wire == 2)
            .map(|g| g.payload)
            .collect();
        let mut live = live_nodes(&nodes, tensors)?.into_iter();
        let mut graph = Vec::with_capacity(f.payload.len() + 64);
        for g in gf {
            let keep = match (g.number, g.wire) {
                (12, _) => false,
                (1, 2) => live.next()?,
                _ => true,
            };
            if keep {
                graph.extend_from_slice(g.raw);
            }
        }
        for tensor in tensors {
            // TypeProto.Tensor { elem_type (1) = FLOAT (1) }
            let tensor_type = [0x08, 0x01];
            let mut type_proto = Vec::new();
            put_bytes(&mut type_proto, 1, &tensor_type);
            let mut value_info = Vec::new();
            put_bytes(&mut value_info, 1, tensor.as_bytes());
            put_bytes(&mut value_info, 2, &type_proto);
            put_bytes(&mut graph, 12, &value_info);
        }
        put_bytes(&mut out, 7, &graph);
    }
    Some(out)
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
}
