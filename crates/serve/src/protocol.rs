//! The wire format of openpi's policy server: each frame one msgpack map, numpy arrays as
//! `msgpack_numpy` writes them (`{"__ndarray__": true, "data": <bytes>, "dtype": "<f4",
//! "shape": [..]}`, scalars as `{"__npgeneric__": true, "data": .., "dtype": ..}`), keys as
//! str or bytes; and the two requests this server answers.

use rmpv::Value;

/// Deepest nesting a request may have (a request is a flat map of arrays and strings).
const MAX_DEPTH: usize = 16;

/// What is wrong with a request: the key and the problem, sent back as a text frame.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("`{key}`: {problem}")]
pub struct RequestError {
    /// The request's key at fault (`<frame>` for the frame as a whole).
    pub key: String,
    /// What is wrong with it.
    pub problem: String,
}

impl RequestError {
    /// An error about `key`.
    pub fn new(key: &str, problem: impl Into<String>) -> Self {
        Self { key: key.to_owned(), problem: problem.into() }
    }
}

/// A numpy array from a frame.
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    /// numpy's dtype string, e.g. `<f4`, `|u1`.
    pub dtype: String,
    /// The shape.
    pub shape: Vec<usize>,
    /// The values' bytes in C order.
    pub data: Vec<u8>,
}

impl NdArray {
    /// The values as `f32`, from `<f4` or `<f8`; non-finite values are refused.
    pub fn floats(&self, key: &str) -> Result<Vec<f32>, RequestError> {
        let values: Vec<f32> = match self.dtype.as_str() {
            "<f4" => {
                self.data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
            }
            "<f8" => self
                .data
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")) as f32)
                .collect(),
            other => {
                return Err(RequestError::new(
                    key,
                    format!("dtype {other}, expected float32 (<f4) or float64 (<f8)"),
                ));
            }
        };
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(RequestError::new(key, format!("value {i} is {} (NaN or infinite)", values[i])));
        }
        Ok(values)
    }

    /// The number of values the shape holds.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether it holds no value.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A frame decoded into its top-level map.
#[derive(Clone, Debug)]
pub struct Frame {
    entries: Vec<(String, Value)>,
}

impl Frame {
    /// Decodes one binary frame; it must be a single msgpack map with string keys.
    pub fn decode(bytes: &[u8]) -> Result<Self, RequestError> {
        let mut reader = bytes;
        let value = rmpv::decode::read_value_with_max_depth(&mut reader, MAX_DEPTH)
            .map_err(|e| RequestError::new("<frame>", format!("not msgpack: {e}")))?;
        if !reader.is_empty() {
            return Err(RequestError::new(
                "<frame>",
                format!("{} bytes after the msgpack map", reader.len()),
            ));
        }
        let Value::Map(map) = value else {
            return Err(RequestError::new("<frame>", "a request is a msgpack map"));
        };
        let mut entries = Vec::with_capacity(map.len());
        for (key, value) in map {
            let key =
                text(&key).ok_or_else(|| RequestError::new("<frame>", "a key is neither str nor bytes"))?;
            entries.push((key, value));
        }
        Ok(Self { entries })
    }

    /// The value under `key`, if any.
    pub fn get(&self, key: &str) -> Option<&Value> {
        self.entries.iter().find(|(k, _)| k == key).map(|(_, v)| v)
    }

    /// The keys, in the frame's order.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.entries.iter().map(|(k, _)| k.as_str())
    }

    /// A required numpy array.
    pub fn array(&self, key: &str) -> Result<NdArray, RequestError> {
        let value = self.get(key).ok_or_else(|| RequestError::new(key, "missing"))?;
        ndarray(value, key)
    }

    /// A required string (str, or bytes holding UTF-8).
    pub fn text(&self, key: &str) -> Result<String, RequestError> {
        let value = self.get(key).ok_or_else(|| RequestError::new(key, "missing"))?;
        text(value).ok_or_else(|| RequestError::new(key, "expected a string"))
    }

    /// An optional list of strings.
    pub fn texts(&self, key: &str) -> Result<Option<Vec<String>>, RequestError> {
        match self.get(key) {
            None | Some(Value::Nil) => Ok(None),
            Some(Value::Array(items)) => items
                .iter()
                .map(|item| text(item).ok_or_else(|| RequestError::new(key, "expected a list of strings")))
                .collect::<Result<Vec<_>, _>>()
                .map(Some),
            Some(_) => Err(RequestError::new(key, "expected a list of strings")),
        }
    }
}

fn text(value: &Value) -> Option<String> {
    match value {
        Value::String(s) => s.as_str().map(str::to_owned),
        Value::Binary(b) => String::from_utf8(b.clone()).ok(),
        _ => None,
    }
}

/// Reads a `msgpack_numpy` array (a 0-d `__npgeneric__` scalar is refused: every input
/// here is an array).
fn ndarray(value: &Value, key: &str) -> Result<NdArray, RequestError> {
    let Value::Map(map) = value else {
        return Err(RequestError::new(key, "expected a numpy array (msgpack_numpy's __ndarray__ map)"));
    };
    let field = |name: &str| map.iter().find(|(k, _)| text(k).as_deref() == Some(name)).map(|(_, v)| v);
    if field("__ndarray__") != Some(&Value::Boolean(true)) {
        let found = if field("__npgeneric__").is_some() { "a numpy scalar" } else { "a map" };
        return Err(RequestError::new(key, format!("expected a numpy array, found {found}")));
    }
    let dtype =
        field("dtype").and_then(text).ok_or_else(|| RequestError::new(key, "array without a dtype"))?;
    let shape = match field("shape") {
        Some(Value::Array(dims)) => dims
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| RequestError::new(key, "array shape is not a list of sizes"))?,
        _ => return Err(RequestError::new(key, "array without a shape")),
    };
    let data = match field("data") {
        Some(Value::Binary(bytes)) => bytes.clone(),
        _ => return Err(RequestError::new(key, "array without its data bytes")),
    };
    let width = match dtype.as_str() {
        "|u1" | "<u1" | "u1" => 1,
        "<f4" => 4,
        "<f8" => 8,
        other => return Err(RequestError::new(key, format!("unsupported dtype {other}"))),
    };
    let count = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
    if count.and_then(|n| n.checked_mul(width)) != Some(data.len()) {
        return Err(RequestError::new(
            key,
            format!("{} data bytes do not fill shape {shape:?} of dtype {dtype}", data.len()),
        ));
    }
    Ok(NdArray { dtype, shape, data })
}

/// A `float32` array as `msgpack_numpy` writes it.
pub fn float_array(values: &[f32], shape: &[usize]) -> Value {
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    Value::Map(vec![
        (Value::from("__ndarray__"), Value::Boolean(true)),
        (Value::from("data"), Value::Binary(data)),
        (Value::from("dtype"), Value::from("<f4")),
        (Value::from("shape"), Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect())),
    ])
}

/// A `uint8` array as `msgpack_numpy` writes it (for clients written in Rust and tests).
pub fn byte_array(values: &[u8], shape: &[usize]) -> Value {
    Value::Map(vec![
        (Value::from("__ndarray__"), Value::Boolean(true)),
        (Value::from("data"), Value::Binary(values.to_vec())),
        (Value::from("dtype"), Value::from("|u1")),
        (Value::from("shape"), Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect())),
    ])
}

/// A map with string keys.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(entries.into_iter().map(|(k, v)| (Value::from(k), v)).collect())
}

/// One msgpack frame.
pub fn encode(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, value).expect("writing to memory");
    out
}

/// A JSON value as msgpack (for the metadata frame).
pub fn from_json(value: &serde_json::Value) -> Value {
    match value {
        serde_json::Value::Null => Value::Nil,
        serde_json::Value::Bool(b) => Value::Boolean(*b),
        serde_json::Value::Number(n) => match (n.as_u64(), n.as_i64()) {
            (Some(u), _) => Value::from(u),
            (None, Some(i)) => Value::from(i),
            _ => Value::F64(n.as_f64().unwrap_or(f64::NAN)),
        },
        serde_json::Value::String(s) => Value::from(s.as_str()),
        serde_json::Value::Array(items) => Value::Array(items.iter().map(from_json).collect()),
        serde_json::Value::Object(fields) => {
            Value::Map(fields.iter().map(|(k, v)| (Value::from(k.as_str()), from_json(v))).collect())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn arrays_decode_with_str_or_bytes_keys_and_refuse_what_does_not_add_up() {
        let frame = encode(&map(vec![
            ("state", float_array(&[1.0, -2.0], &[2])),
            ("image", byte_array(&[0; 12], &[2, 2, 3])),
            ("prompt", Value::Binary(b"open it".to_vec())),
        ]));
        let frame = Frame::decode(&frame).unwrap();
        assert_eq!(frame.array("state").unwrap().floats("state").unwrap(), [1.0, -2.0]);
        assert_eq!(frame.array("image").unwrap().shape, [2, 2, 3]);
        assert_eq!(frame.text("prompt").unwrap(), "open it");
        assert_eq!(frame.array("missing").unwrap_err().to_string(), "`missing`: missing");

        // Keys as bytes, as openpi's msgpack_numpy writes them.
        let bytes_keys = Value::Map(vec![(
            Value::Binary(b"state".to_vec()),
            Value::Map(vec![
                (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
                (Value::Binary(b"data".to_vec()), Value::Binary(1.5f64.to_le_bytes().to_vec())),
                (Value::Binary(b"dtype".to_vec()), Value::from("<f8")),
                (Value::Binary(b"shape".to_vec()), Value::Array(vec![Value::from(1u64)])),
            ]),
        )]);
        let frame = Frame::decode(&encode(&bytes_keys)).unwrap();
        assert_eq!(frame.array("state").unwrap().floats("state").unwrap(), [1.5]);

        let short = map(vec![(
            "state",
            Value::Map(vec![
                (Value::from("__ndarray__"), Value::Boolean(true)),
                (Value::from("data"), Value::Binary(vec![0; 7])),
                (Value::from("dtype"), Value::from("<f4")),
                (Value::from("shape"), Value::Array(vec![Value::from(2u64)])),
            ]),
        )]);
        let error = Frame::decode(&encode(&short)).unwrap().array("state").unwrap_err().to_string();
        assert!(error.contains("7 data bytes do not fill shape [2]"), "{error}");
        let nan = Frame::decode(&encode(&map(vec![("state", float_array(&[0.0, f32::NAN], &[2]))]))).unwrap();
        assert!(nan.array("state").unwrap().floats("state").unwrap_err().to_string().contains("NaN"));
        assert!(Frame::decode(&encode(&Value::from(3u64))).unwrap_err().to_string().contains("map"));
    }

    proptest! {
        #[test]
        fn the_decoder_never_panics_on_any_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
            if let Ok(frame) = Frame::decode(&bytes) {
                for key in frame.keys().map(str::to_owned).collect::<Vec<_>>() {
                    let _ = frame.array(&key).map(|a| a.floats(&key));
                    let _ = frame.text(&key);
                    let _ = frame.texts(&key);
                }
            }
        }
    }
}
