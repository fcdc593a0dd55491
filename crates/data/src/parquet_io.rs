//! Whole-file parquet reads and writes with errors that name the file. Random access to data
//! files lives in [`crate::lerobot::reader`].

use crate::error::{DataError, Origin, Result};
use arrow_array::RecordBatch;
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use std::collections::HashMap;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

/// Options of [`write_parquet`].
#[derive(Clone, Debug, Default)]
pub struct WriteOptions {
    /// Key-value metadata stored in the file footer.
    pub metadata: HashMap<String, String>,
}

/// Writer properties shared by every parquet file the project writes: snappy, as pyarrow and
/// LeRobot default to, and no `created_by` version drift between runs.
pub(crate) fn writer_properties(metadata: &HashMap<String, String>) -> WriterProperties {
    let mut kv: Vec<_> =
        metadata.iter().map(|(k, v)| parquet::file::metadata::KeyValue::new(k.clone(), v.clone())).collect();
    kv.sort_by(|a, b| a.key.cmp(&b.key));
    WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_key_value_metadata((!kv.is_empty()).then_some(kv))
        .build()
}

/// Writes `batches` (sharing one schema) to `path`, through a temporary file renamed into
/// place so a crash never leaves a half-written file under the final name.
pub fn write_parquet(path: &Path, batches: &[RecordBatch], options: WriteOptions) -> Result<()> {
    let Some(first) = batches.first() else {
        return Err(DataError::invalid(Origin::file(path), "nothing to write"));
    };
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
    }
    let tmp = path.with_extension("parquet.tmp");
    let file = File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    let parquet_err = |source| DataError::Parquet { at: Origin::file(path), source };
    let arrow_err = |source| DataError::Arrow { at: Origin::file(path), source };
    // pyarrow takes a file's schema metadata from the embedded Arrow schema when there is one
    // (as this writer embeds it), not from the footer's key-value pairs: the metadata goes in
    // both, or pandas never sees e.g. the `pandas` index of LeRobot's tasks.parquet.
    let mut schema_metadata = first.schema().metadata().clone();
    schema_metadata.extend(options.metadata.clone());
    let schema = Arc::new(first.schema().as_ref().clone().with_metadata(schema_metadata));
    let mut writer = ArrowWriter::try_new(file, schema.clone(), Some(writer_properties(&options.metadata)))
        .map_err(parquet_err)?;
    for batch in batches {
        let batch = batch.clone().with_schema(schema.clone()).map_err(arrow_err)?;
        writer.write(&batch).map_err(parquet_err)?;
    }
    writer.close().map_err(parquet_err)?;
    std::fs::rename(&tmp, path).map_err(|e| DataError::io(path, e))
}

/// Reads a whole parquet file, optionally only the named root columns.
pub fn read_parquet(path: &Path, columns: Option<&[&str]>) -> Result<Vec<RecordBatch>> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let parquet_err = |source| DataError::Parquet { at: Origin::file(path), source };
    let mut builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(parquet_err)?;
    if let Some(columns) = columns {
        let schema = builder.schema().clone();
        let roots: Vec<usize> = columns.iter().filter_map(|c| schema.index_of(c).ok()).collect();
        let mask = parquet::arrow::ProjectionMask::roots(builder.parquet_schema(), roots);
        builder = builder.with_projection(mask);
    }
    let reader = builder.with_batch_size(65_536).build().map_err(parquet_err)?;
    reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|source| DataError::Arrow { at: Origin::file(path), source })
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow_array::{ArrayRef, Int64Array};

    #[test]
    fn metadata_reaches_the_embedded_arrow_schema_that_pyarrow_reads() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.parquet");
        let batch =
            RecordBatch::try_from_iter([("a", Arc::new(Int64Array::from(vec![1, 2])) as ArrayRef)]).unwrap();
        let options = WriteOptions { metadata: HashMap::from([("pandas".to_string(), "{}".to_string())]) };
        write_parquet(&path, &[batch], options).unwrap();
        let builder = ParquetRecordBatchReaderBuilder::try_new(File::open(&path).unwrap()).unwrap();
        let footer = builder.metadata().file_metadata().key_value_metadata().unwrap();
        assert!(footer.iter().any(|kv| kv.key == "pandas" && kv.value.as_deref() == Some("{}")));
        // The Rust reader merges the footer into the schema it returns; pyarrow does not, so
        // decode the embedded schema itself.
        let embedded = footer.iter().find(|kv| kv.key == parquet::arrow::ARROW_SCHEMA_META_KEY).unwrap();
        use base64::Engine;
        let ipc =
            base64::engine::general_purpose::STANDARD.decode(embedded.value.as_deref().unwrap()).unwrap();
        let schema = arrow_ipc::convert::try_schema_from_ipc_buffer(&ipc).unwrap();
        assert_eq!(schema.metadata().get("pandas").map(String::as_str), Some("{}"));
    }
}
