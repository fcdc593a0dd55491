//! Scaled dot-product attention over burn's fused `attention` op, with grouped
//! key/value heads and the two masks the model needs: a prefix-LM mask for the
//! backbone and a key-padding mask for the selector heads.
//!
//! Masks are boolean `[batch, 1, queries, keys]` tensors where `true` blocks the
//! key; they broadcast over heads when applied.

use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;
use burn::tensor::{Bool, Device, Tensor, TensorData};

/// Attention of `query` over `key`/`value`, repeating each key/value head for
/// `heads / kv_heads` query heads (multi-query and grouped-query attention).
///
/// # Shapes
/// - `query`: `[batch, heads, queries, head_dim]`
/// - `key`, `value`: `[batch, kv_heads, keys, head_dim]`
/// - `blocked`: `[batch, 1, queries, keys]`, `true` hides the key from the query
/// - output: `[batch, heads, queries, head_dim]`
pub fn scaled_dot_product(
    query: Tensor<4>,
    key: Tensor<4>,
    value: Tensor<4>,
    blocked: Option<Tensor<4, Bool>>,
    scale: f64,
) -> Tensor<4> {
    let [batch, heads, queries, _] = query.dims();
    let key = repeat_kv(key, heads);
    let value = repeat_kv(value, heads);
    let keys = key.dims()[2];
    let blocked = blocked.map(|mask| mask.expand([batch, heads, queries, keys]));
    let options = AttentionModuleOptions { scale: Some(scale), softcap: None, is_causal: false };
    attention(query, key, value, blocked, None, options)
}

/// `[batch, kv_heads, seq, head_dim]` → `[batch, heads, seq, head_dim]`, each key/value
/// head serving a contiguous group of query heads (HF's `repeat_kv` order).
fn repeat_kv(x: Tensor<4>, heads: usize) -> Tensor<4> {
    let [batch, kv_heads, seq, head_dim] = x.dims();
    if kv_heads == heads {
        return x;
    }
    assert!(heads % kv_heads == 0, "{heads} query heads cannot share {kv_heads} key/value heads");
    let groups = heads / kv_heads;
    x.unsqueeze_dim::<5>(2) // [batch, kv_heads, 1, seq, head_dim]
        .expand([batch, kv_heads, groups, seq, head_dim])
        .reshape([batch, heads, seq, head_dim])
}

/// Prefix-LM mask over right-padded sequences: query `i` of a sequence with
/// `prefix` prefix tokens and `len` real tokens sees key `j < len` iff `j < prefix`
/// or `j ≤ i` (bidirectional prefix, causal suffix). Padding queries attend
/// causally so no row is empty; their outputs are never read.
///
/// # Shapes
/// - output: `[batch, 1, seq, seq]`
pub fn prefix_lm_mask(prefix: &[usize], len: &[usize], seq: usize, device: &Device) -> Tensor<4, Bool> {
    assert_eq!(prefix.len(), len.len(), "one prefix length per sequence");
    let mut blocked = Vec::with_capacity(prefix.len() * seq * seq);
    for (&prefix, &len) in prefix.iter().zip(len) {
        for i in 0..seq {
            for j in 0..seq {
                let visible = if i < len { j < len && (j < prefix || j <= i) } else { j <= i };
                blocked.push(!visible);
            }
        }
    }
    Tensor::from_data(TensorData::new(blocked, [prefix.len(), 1, seq, seq]), device)
}

/// Key-padding mask: every query sees exactly the keys marked valid.
///
/// # Shapes
/// - `valid`: `[batch, keys]`
/// - output: `[batch, 1, queries, keys]`
pub fn blocked_keys(valid: Tensor<2, Bool>, queries: usize) -> Tensor<4, Bool> {
    let [batch, keys] = valid.dims();
    valid.bool_not().reshape([batch, 1, 1, keys]).expand([batch, 1, queries, keys])
}

/// Splits the feature axis into heads.
///
/// # Shapes
/// - `x`: `[batch, seq, heads · head_dim]` → `[batch, heads, seq, head_dim]`
pub fn split_heads(x: Tensor<3>, heads: usize) -> Tensor<4> {
    let [batch, seq, width] = x.dims();
    assert!(width % heads == 0, "width {width} does not split into {heads} heads");
    x.reshape([batch, seq, heads, width / heads]).swap_dims(1, 2)
}

/// Inverse of [`split_heads`].
///
/// # Shapes
/// - `x`: `[batch, heads, seq, head_dim]` → `[batch, seq, heads · head_dim]`
pub fn merge_heads(x: Tensor<4>) -> Tensor<3> {
    let [batch, heads, seq, head_dim] = x.dims();
    x.swap_dims(1, 2).reshape([batch, seq, heads * head_dim])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, device, random};

    #[test]
    fn grouped_heads_serve_contiguous_query_heads() {
        let device = device();
        let q = random([2, 4, 3, 8], 1, &device);
        let k = random([2, 2, 5, 8], 2, &device);
        let v = random([2, 2, 5, 8], 3, &device);
        // Query heads 0–1 share key/value head 0, heads 2–3 share head 1.
        let repeat = |t: Tensor<4>| {
            Tensor::cat(
                vec![
                    t.clone().narrow(1, 0, 1),
                    t.clone().narrow(1, 0, 1),
                    t.clone().narrow(1, 1, 1),
                    t.narrow(1, 1, 1),
                ],
                1,
            )
        };
        let grouped = scaled_dot_product(q.clone(), k.clone(), v.clone(), None, 0.3);
        let explicit = scaled_dot_product(q, repeat(k), repeat(v), None, 0.3);
        assert_close(&grouped, &explicit, 1e-6);
    }

    #[test]
    fn prefix_lm_mask_is_bidirectional_then_causal_and_hides_padding() {
        let device = device();
        let mask = prefix_lm_mask(&[2], &[4], 5, &device).into_data().try_to_vec::<bool>().unwrap();
        let row = |i: usize| mask[i * 5..(i + 1) * 5].iter().map(|&blocked| !blocked).collect::<Vec<_>>();
        assert_eq!(row(0), [true, true, false, false, false]); // prefix sees the whole prefix
        assert_eq!(row(2), [true, true, true, false, false]); // suffix is causal
        assert_eq!(row(3), [true, true, true, true, false]); // padding key 4 hidden
    }
}
