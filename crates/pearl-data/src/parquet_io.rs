//! Reading arrow columns out of parquet files, with errors that name the file and column.

use anyhow::{bail, Context, Result};
use arrow::array::{
    Array, AsArray, BinaryArray, BooleanArray, LargeBinaryArray, LargeStringArray, StringArray,
    StructArray,
};
use arrow::datatypes::{
    DataType, Float16Type, Float32Type, Float64Type, Int16Type, Int32Type, Int64Type, Int8Type,
    UInt16Type, UInt32Type, UInt64Type, UInt8Type,
};
use arrow::record_batch::RecordBatch;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::path::Path;

/// All record batches of a parquet file.
pub fn read_batches(path: &Path) -> Result<Vec<RecordBatch>> {
    let file = std::fs::File::open(path)
        .with_context(|| format!("cannot open parquet file {}", path.display()))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .with_context(|| format!("{} is not a readable parquet file", path.display()))?
        .with_batch_size(1024)
        .build()
        .with_context(|| format!("cannot read {}", path.display()))?;
    let mut out = Vec::new();
    for b in reader {
        out.push(b.with_context(|| format!("corrupt parquet data in {}", path.display()))?);
    }
    Ok(out)
}

pub fn column<'a>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a dyn Array> {
    batch
        .column_by_name(name)
        .map(|c| c.as_ref())
        .with_context(|| format!("{}: missing column `{name}`", path.display()))
}

pub fn has_column(batch: &RecordBatch, name: &str) -> bool {
    batch.column_by_name(name).is_some()
}

/// Append every scalar of `arr` (numbers, bools, nested lists of them) to `out` as f64, in
/// row-major order. Nulls become NaN.
pub fn flatten_numeric(arr: &dyn Array, out: &mut Vec<f64>) -> Result<()> {
    macro_rules! prim {
        ($t:ty) => {{
            let a = arr.as_primitive::<$t>();
            for i in 0..a.len() {
                out.push(if a.is_null(i) {
                    f64::NAN
                } else {
                    a.value(i) as f64
                });
            }
        }};
    }
    match arr.data_type() {
        DataType::Float32 => prim!(Float32Type),
        DataType::Float64 => prim!(Float64Type),
        DataType::Int64 => prim!(Int64Type),
        DataType::Int32 => prim!(Int32Type),
        DataType::Int16 => prim!(Int16Type),
        DataType::Int8 => prim!(Int8Type),
        DataType::UInt64 => prim!(UInt64Type),
        DataType::UInt32 => prim!(UInt32Type),
        DataType::UInt16 => prim!(UInt16Type),
        DataType::UInt8 => prim!(UInt8Type),
        DataType::Float16 => {
            let a = arr.as_primitive::<Float16Type>();
            for i in 0..a.len() {
                out.push(a.value(i).to_f64());
            }
        }
        DataType::Boolean => {
            let a = arr
                .as_any()
                .downcast_ref::<BooleanArray>()
                .context("boolean column")?;
            for i in 0..a.len() {
                out.push(if a.value(i) { 1.0 } else { 0.0 });
            }
        }
        DataType::FixedSizeList(_, _) => {
            let a = arr.as_fixed_size_list();
            for i in 0..a.len() {
                flatten_numeric(a.value(i).as_ref(), out)?;
            }
        }
        DataType::List(_) => {
            let a = arr.as_list::<i32>();
            for i in 0..a.len() {
                flatten_numeric(a.value(i).as_ref(), out)?;
            }
        }
        DataType::LargeList(_) => {
            let a = arr.as_list::<i64>();
            for i in 0..a.len() {
                flatten_numeric(a.value(i).as_ref(), out)?;
            }
        }
        t => bail!("unsupported numeric column type {t}"),
    }
    Ok(())
}

/// Per-row values of a numeric column, each row flattened; checks each row has `numel` values.
pub fn numeric_rows(arr: &dyn Array, numel: usize, out: &mut Vec<f32>) -> Result<()> {
    let mut tmp = Vec::new();
    flatten_numeric(arr, &mut tmp)?;
    if tmp.len() != arr.len() * numel {
        bail!(
            "{} rows hold {} values, expected {numel} per row",
            arr.len(),
            tmp.len()
        );
    }
    out.extend(tmp.iter().map(|&v| v as f32));
    Ok(())
}

pub fn i64_values(arr: &dyn Array) -> Result<Vec<i64>> {
    let mut tmp = Vec::new();
    flatten_numeric(arr, &mut tmp)?;
    if tmp.len() != arr.len() {
        bail!("expected one integer per row");
    }
    Ok(tmp.iter().map(|&v| v as i64).collect())
}

pub fn f64_values(arr: &dyn Array) -> Result<Vec<f64>> {
    let mut tmp = Vec::new();
    flatten_numeric(arr, &mut tmp)?;
    if tmp.len() != arr.len() {
        bail!("expected one number per row");
    }
    Ok(tmp)
}

/// Strings of a `string` / `large_string` column, or of a list-of-strings column (one Vec
/// per row).
pub fn string_lists(arr: &dyn Array) -> Result<Vec<Vec<String>>> {
    fn strings(arr: &dyn Array) -> Result<Vec<String>> {
        if let Some(a) = arr.as_any().downcast_ref::<StringArray>() {
            return Ok((0..a.len()).map(|i| a.value(i).to_string()).collect());
        }
        if let Some(a) = arr.as_any().downcast_ref::<LargeStringArray>() {
            return Ok((0..a.len()).map(|i| a.value(i).to_string()).collect());
        }
        if let DataType::Utf8View = arr.data_type() {
            let a = arr.as_string_view();
            return Ok((0..a.len()).map(|i| a.value(i).to_string()).collect());
        }
        bail!("expected a string column, found {}", arr.data_type())
    }
    match arr.data_type() {
        DataType::List(_) => {
            let a = arr.as_list::<i32>();
            (0..a.len()).map(|i| strings(a.value(i).as_ref())).collect()
        }
        DataType::LargeList(_) => {
            let a = arr.as_list::<i64>();
            (0..a.len()).map(|i| strings(a.value(i).as_ref())).collect()
        }
        _ => Ok(strings(arr)?.into_iter().map(|s| vec![s]).collect()),
    }
}

/// Encoded image bytes of an HF `Image` column (`struct<bytes: binary, path: string>`) or a
/// plain binary column.
pub fn image_bytes(arr: &dyn Array) -> Result<Vec<Option<Vec<u8>>>> {
    fn bin(arr: &dyn Array) -> Result<Vec<Option<Vec<u8>>>> {
        if let Some(a) = arr.as_any().downcast_ref::<BinaryArray>() {
            return Ok((0..a.len())
                .map(|i| (!a.is_null(i)).then(|| a.value(i).to_vec()))
                .collect());
        }
        if let Some(a) = arr.as_any().downcast_ref::<LargeBinaryArray>() {
            return Ok((0..a.len())
                .map(|i| (!a.is_null(i)).then(|| a.value(i).to_vec()))
                .collect());
        }
        if let DataType::BinaryView = arr.data_type() {
            let a = arr.as_binary_view();
            return Ok((0..a.len())
                .map(|i| (!a.is_null(i)).then(|| a.value(i).to_vec()))
                .collect());
        }
        bail!("expected image bytes, found {}", arr.data_type())
    }
    if let Some(s) = arr.as_any().downcast_ref::<StructArray>() {
        let bytes = s
            .column_by_name("bytes")
            .context("image struct has no `bytes` field")?;
        let mut v = bin(bytes.as_ref())?;
        for (i, x) in v.iter_mut().enumerate() {
            if s.is_null(i) {
                *x = None;
            }
        }
        return Ok(v);
    }
    bin(arr)
}
