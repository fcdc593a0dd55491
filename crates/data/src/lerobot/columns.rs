//! Conversions from Arrow columns to plain vectors, accepting every physical layout LeRobot
//! and its tools produce (`FixedSizeList` or `List` of float, scalar float, int64 or int32).

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, LargeBinaryArray, ListArray, StructArray,
};
use arrow_schema::DataType;

/// Why a column could not be converted; the caller adds file, episode and field.
pub(crate) type ColumnResult<T> = Result<T, String>;

/// Describes a data type for error messages, e.g. `list<float32>`.
pub(crate) fn describe(data_type: &DataType) -> String {
    match data_type {
        DataType::List(f) | DataType::LargeList(f) => format!("list<{}>", describe(f.data_type())),
        DataType::FixedSizeList(f, n) => format!("fixed_size_list<{}>[{n}]", describe(f.data_type())),
        DataType::Struct(fields) => {
            let inner: Vec<String> =
                fields.iter().map(|f| format!("{}: {}", f.name(), describe(f.data_type()))).collect();
            format!("struct<{}>", inner.join(", "))
        }
        other => other.to_string().to_lowercase(),
    }
}

/// Whether a data type can hold a float vector feature of `dim` values per row.
pub(crate) fn is_float_vector(data_type: &DataType, dim: usize) -> bool {
    let float = |dt: &DataType| matches!(dt, DataType::Float32 | DataType::Float64);
    match data_type {
        DataType::List(f) | DataType::LargeList(f) => float(f.data_type()),
        DataType::FixedSizeList(f, n) => float(f.data_type()) && *n as usize == dim,
        dt => dim == 1 && float(dt),
    }
}

/// Whether a data type is LeRobot's image struct `{bytes: binary, path: string}`.
pub(crate) fn is_image_struct(data_type: &DataType) -> bool {
    match data_type {
        DataType::Struct(fields) => fields.iter().any(|f| {
            f.name() == "bytes" && matches!(f.data_type(), DataType::Binary | DataType::LargeBinary)
        }),
        _ => false,
    }
}

/// Appends a scalar float column (float64 or float32) to `out` at full precision, as
/// timestamps need it.
pub(crate) fn extend_f64s(column: &ArrayRef, out: &mut Vec<f64>) -> ColumnResult<()> {
    if column.null_count() > 0 {
        return Err(format!("{} null rows", column.null_count()));
    }
    match column.data_type() {
        DataType::Float64 => out.extend(column.as_primitive::<Float64Type>().values().iter().copied()),
        DataType::Float32 => {
            out.extend(column.as_primitive::<Float32Type>().values().iter().map(|&v| f64::from(v)))
        }
        other => return Err(format!("type {}, expected float64", describe(other))),
    }
    Ok(())
}

/// Appends a float vector column (`dim` values per row) to `out`, row-major.
/// Returns the first row whose length differs from `dim`, as an error.
pub(crate) fn extend_float_vectors(column: &ArrayRef, dim: usize, out: &mut Vec<f32>) -> ColumnResult<()> {
    if column.null_count() > 0 {
        return Err(format!("{} null rows", column.null_count()));
    }
    match column.data_type() {
        DataType::List(_) => {
            let list = column.as_list::<i32>();
            check_list_lengths(list, dim)?;
            extend_floats(
                list.values(),
                list.value_offsets()[0] as usize,
                list.value_offsets()[list.len()] as usize,
                out,
            )
        }
        DataType::LargeList(_) => {
            let list = column.as_list::<i64>();
            let offsets = list.value_offsets();
            for row in 0..list.len() {
                let len = (offsets[row + 1] - offsets[row]) as usize;
                if len != dim {
                    return Err(format!("row {row} has {len} values, expected {dim}"));
                }
            }
            extend_floats(list.values(), offsets[0] as usize, offsets[list.len()] as usize, out)
        }
        DataType::FixedSizeList(_, n) => {
            let list: &FixedSizeListArray = column.as_fixed_size_list();
            if *n as usize != dim {
                return Err(format!("fixed_size_list of {n} values, expected {dim}"));
            }
            let start = list.offset() * dim;
            extend_floats(list.values(), start, start + list.len() * dim, out)
        }
        DataType::Float32 | DataType::Float64 if dim == 1 => extend_floats(column, 0, column.len(), out),
        other => Err(format!("type {} cannot hold {dim} floats per row", describe(other))),
    }
}

fn check_list_lengths(list: &ListArray, dim: usize) -> ColumnResult<()> {
    let offsets = list.value_offsets();
    for row in 0..list.len() {
        let len = (offsets[row + 1] - offsets[row]) as usize;
        if len != dim {
            return Err(format!("row {row} has {len} values, expected {dim}"));
        }
    }
    Ok(())
}

fn extend_floats(values: &ArrayRef, start: usize, end: usize, out: &mut Vec<f32>) -> ColumnResult<()> {
    match values.data_type() {
        DataType::Float32 => {
            out.extend_from_slice(&values.as_primitive::<Float32Type>().values()[start..end]);
            Ok(())
        }
        DataType::Float64 => {
            out.extend(values.as_primitive::<Float64Type>().values()[start..end].iter().map(|&v| v as f32));
            Ok(())
        }
        other => Err(format!("list items of type {}, expected float32", describe(other))),
    }
}

/// The values of a string column (`Utf8`, `LargeUtf8`, or all-null `Null`), `None` per null
/// row; `None` overall for another type.
pub(crate) fn string_values(column: &ArrayRef) -> Option<Vec<Option<String>>> {
    let n = column.len();
    match column.data_type() {
        DataType::Utf8 => {
            let a = column.as_string::<i32>();
            Some((0..n).map(|i| a.is_valid(i).then(|| a.value(i).to_string())).collect())
        }
        DataType::LargeUtf8 => {
            let a = column.as_string::<i64>();
            Some((0..n).map(|i| a.is_valid(i).then(|| a.value(i).to_string())).collect())
        }
        DataType::Null => Some(vec![None; n]),
        _ => None,
    }
}

/// Appends an integer column to `out`.
pub(crate) fn extend_ints(column: &ArrayRef, out: &mut Vec<i64>) -> ColumnResult<()> {
    if column.null_count() > 0 {
        return Err(format!("{} null rows", column.null_count()));
    }
    match column.data_type() {
        DataType::Int64 => out.extend_from_slice(column.as_primitive::<Int64Type>().values()),
        DataType::Int32 => {
            out.extend(column.as_primitive::<Int32Type>().values().iter().map(|&v| i64::from(v)))
        }
        other => return Err(format!("type {}, expected int64", describe(other))),
    }
    Ok(())
}

/// Appends the `bytes` of an image struct column to `out`, one entry per row.
pub(crate) fn extend_image_bytes(column: &ArrayRef, out: &mut Vec<Vec<u8>>) -> ColumnResult<()> {
    let structs: &StructArray = column
        .as_struct_opt()
        .ok_or_else(|| format!("type {}, expected struct<bytes, path>", describe(column.data_type())))?;
    let bytes =
        structs.column_by_name("bytes").ok_or_else(|| "image struct has no `bytes` field".to_string())?;
    let row_bytes = |row: usize| -> Option<&[u8]> {
        if let Some(b) = bytes.as_any().downcast_ref::<BinaryArray>() {
            (!b.is_null(row)).then(|| b.value(row))
        } else if let Some(b) = bytes.as_any().downcast_ref::<LargeBinaryArray>() {
            (!b.is_null(row)).then(|| b.value(row))
        } else {
            None
        }
    };
    for row in 0..structs.len() {
        match row_bytes(row) {
            Some(b) if !b.is_empty() => out.push(b.to_vec()),
            _ => {
                return Err(format!(
                    "row {row} has no image bytes (images referenced by path only are not supported)"
                ));
            }
        }
    }
    Ok(())
}
