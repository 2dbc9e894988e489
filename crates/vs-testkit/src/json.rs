//! The JSON mutator of every loader's fuzz test: [`JsonEdit`]s (byte-level damage, and
//! structural edits of a parsed document: set, raw literal, delete, add, grow, shrink) drawn
//! by [`edits`] with a loader's own interesting values, applied by [`apply`].

use proptest::prelude::*;
use proptest::sample::Index;
use serde_json::Value;

/// One change to a JSON file.
#[derive(Clone, Debug)]
pub enum JsonEdit {
    Truncate(Index),
    FlipBit(Index, u8),
    SetByte(Index, u8),
    /// Replace the k-th node (any but the root) by a value.
    Set(Index, Value),
    /// Replace the k-th node by raw text (numbers JSON values cannot hold, broken syntax).
    Raw(Index, &'static str),
    /// Drop a member of an object.
    Delete(Index),
    /// Add a member to an object.
    Add(Index, &'static str, Value),
    /// Append to an array (a copy of its last element, or the value) or drop its last element.
    Grow(Index, Value),
    Shrink(Index),
}

/// Literals serde_json's values cannot hold, or broken syntax: what a hand-edited or damaged
/// file may contain, for any JSON loader.
pub const RAW_LITERALS: &[&str] = &[
    "1e999",
    "-1e999",
    "NaN",
    "Infinity",
    "-0",
    "1.0e-400",
    "18446744073709551616",
    "340282366920938463463374607431768211455",
    "340282366920938463463374607431768211456",
    "-340282366920938463463374607431768211456",
    "99999999999999999999999999999999999999999999",
    "0x10",
    "01",
    "1.",
    "+1",
    "[",
    "}",
    "\"\\ud800\"",
    "\"\\u0000\"",
    "",
];

/// One edit: `values` are the loader's own interesting values (set, added or appended),
/// `members` the member names an `Add` may insert.
pub fn edits(
    values: BoxedStrategy<Value>,
    members: &'static [&'static str],
) -> impl Strategy<Value = JsonEdit> {
    prop_oneof![
        1 => any::<Index>().prop_map(JsonEdit::Truncate),
        2 => (any::<Index>(), 0u8..8).prop_map(|(i, b)| JsonEdit::FlipBit(i, b)),
        1 => (any::<Index>(), any::<u8>()).prop_map(|(i, b)| JsonEdit::SetByte(i, b)),
        8 => (any::<Index>(), values.clone()).prop_map(|(i, v)| JsonEdit::Set(i, v)),
        2 => (any::<Index>(), prop::sample::select(RAW_LITERALS))
            .prop_map(|(i, r)| JsonEdit::Raw(i, r)),
        2 => any::<Index>().prop_map(JsonEdit::Delete),
        1 => (any::<Index>(), prop::sample::select(members), values.clone())
            .prop_map(|(i, k, v)| JsonEdit::Add(i, k, v)),
        2 => (any::<Index>(), values.clone()).prop_map(|(i, v)| JsonEdit::Grow(i, v)),
        2 => any::<Index>().prop_map(JsonEdit::Shrink),
    ]
}

/// JSON pointers of every node of `v` below the root, with whether it is an object (true),
/// an array (false) or a scalar (None).
fn nodes(v: &Value, at: &str, out: &mut Vec<(String, Option<bool>)>) {
    let kind = |x: &Value| match x {
        Value::Object(_) => Some(true),
        Value::Array(_) => Some(false),
        _ => None,
    };
    let children: Vec<(String, &Value)> = match v {
        Value::Object(m) => m
            .iter()
            .map(|(k, x)| (k.replace('~', "~0").replace('/', "~1"), x))
            .collect(),
        Value::Array(a) => a
            .iter()
            .enumerate()
            .map(|(i, x)| (i.to_string(), x))
            .collect(),
        _ => Vec::new(),
    };
    for (k, x) in children {
        let p = format!("{at}/{k}");
        out.push((p.clone(), kind(x)));
        nodes(x, &p, out);
    }
}

/// Apply `edits` to JSON text; returns the bytes and whether the untouched original was cut
/// (then it must not load).
pub fn apply(original: &str, edits: &[JsonEdit]) -> (Vec<u8>, bool) {
    const MARK: &str = "\u{1}RAW\u{1}";
    let mut bytes = original.as_bytes().to_vec();
    let mut truncated = false;
    for (n, e) in edits.iter().enumerate() {
        let parsed: Option<Value> = serde_json::from_slice(&bytes).ok();
        let mut all = Vec::new();
        if let Some(v) = &parsed {
            nodes(v, "", &mut all);
        }
        let pick = |f: &dyn Fn(Option<bool>) -> bool, i: &Index| -> Option<String> {
            let c: Vec<&String> = all.iter().filter(|e| f(e.1)).map(|e| &e.0).collect();
            (!c.is_empty()).then(|| c[i.index(c.len())].clone())
        };
        let mut raw = None;
        let edited = parsed.clone().and_then(|mut v| {
            match e {
                JsonEdit::Set(i, x) => *v.pointer_mut(&pick(&|_| true, i)?)? = x.clone(),
                JsonEdit::Raw(i, r) => {
                    *v.pointer_mut(&pick(&|_| true, i)?)? = Value::from(MARK);
                    raw = Some(*r);
                }
                JsonEdit::Delete(i) => {
                    let p = pick(&|_| true, i)?;
                    let (parent, key) = p.rsplit_once('/')?;
                    let obj = if parent.is_empty() {
                        Some(&mut v)
                    } else {
                        v.pointer_mut(parent)
                    }?;
                    obj.as_object_mut()?
                        .remove(&key.replace("~1", "/").replace("~0", "~"));
                }
                JsonEdit::Add(i, k, x) => {
                    let obj = match pick(&|k| k == Some(true), i) {
                        Some(p) => v.pointer_mut(&p)?,
                        None => &mut v,
                    };
                    obj.as_object_mut()?.insert(k.to_string(), x.clone());
                }
                JsonEdit::Grow(i, x) => {
                    let arr = v
                        .pointer_mut(&pick(&|k| k == Some(false), i)?)?
                        .as_array_mut()?;
                    let item = if i.index(2) == 0 {
                        arr.last().cloned().unwrap_or_else(|| x.clone())
                    } else {
                        x.clone()
                    };
                    arr.push(item);
                }
                JsonEdit::Shrink(i) => {
                    v.pointer_mut(&pick(&|k| k == Some(false), i)?)?
                        .as_array_mut()?
                        .pop();
                }
                _ => return None,
            }
            Some(v)
        });
        match (e, edited) {
            (JsonEdit::Truncate(i), _) => {
                truncated |= crate::bytes::truncate(&mut bytes, i) && n == 0
            }
            (JsonEdit::FlipBit(i, b), _) => crate::bytes::flip_bit(&mut bytes, i, *b),
            (JsonEdit::SetByte(i, x), _) => crate::bytes::set_byte(&mut bytes, i, *x),
            (_, Some(v)) => {
                let mut text = serde_json::to_string(&v).unwrap();
                if let Some(r) = raw {
                    text = text.replacen(&serde_json::to_string(MARK).unwrap(), r, 1);
                }
                bytes = text.into_bytes();
            }
            (_, None) => {}
        }
    }
    (bytes, truncated)
}
