//! Corrupt or missing files give an error naming the file, never a panic.

mod common;

use common::{copy_dir, fixture_dir, have_ffmpeg};
use pearl_data::LeRobotDataset;

fn broken_copy() -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    copy_dir(&fixture_dir(), &root);
    (dir, root)
}

fn open_err(root: &std::path::Path) -> String {
    format!("{:#}", LeRobotDataset::open(root).unwrap_err())
}

#[test]
fn missing_or_corrupt_parquet_names_the_file() {
    let (_d, root) = broken_copy();
    let data = root.join("data/chunk-000/file-000.parquet");
    std::fs::write(&data, b"PAR1 this is not parquet").unwrap();
    let e = open_err(&root);
    assert!(e.contains("data/chunk-000/file-000.parquet"), "{e}");
    std::fs::remove_file(&data).unwrap();
    let e = open_err(&root);
    assert!(e.contains("data/chunk-000/file-000.parquet"), "{e}");

    // Truncated file (valid header, cut in the middle).
    let (_d2, root2) = broken_copy();
    let data2 = root2.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&data2).unwrap();
    std::fs::write(&data2, &bytes[..bytes.len() / 2]).unwrap();
    let e = open_err(&root2);
    assert!(e.contains("file-000.parquet"), "{e}");

    let (_d3, root3) = broken_copy();
    std::fs::write(root3.join("meta/tasks.parquet"), b"").unwrap();
    assert!(open_err(&root3).contains("meta/tasks.parquet"));

    let (_d4, root4) = broken_copy();
    std::fs::remove_dir_all(root4.join("meta/episodes")).unwrap();
    assert!(open_err(&root4).contains("meta/episodes"));

    let (_d5, root5) = broken_copy();
    std::fs::write(root5.join("meta/info.json"), b"{\"codebase_version\": ").unwrap();
    assert!(open_err(&root5).contains("meta/info.json"));

    assert!(open_err(std::path::Path::new("/nonexistent/ds")).contains("/nonexistent/ds"));
}

#[test]
fn missing_or_corrupt_video_names_the_file() {
    if !have_ffmpeg() {
        return;
    }
    let (_d, root) = broken_copy();
    let mp4 = root.join("videos/observation.images.wrist_image/chunk-000/file-000.mp4");
    std::fs::write(&mp4, b"not an mp4 at all").unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let e = format!(
        "{:#}",
        ds.image("observation.images.wrist_image", 0).unwrap_err()
    );
    assert!(e.contains("file-000.mp4"), "{e}");
    std::fs::remove_file(&mp4).unwrap();
    let e = format!(
        "{:#}",
        ds.image("observation.images.wrist_image", 3).unwrap_err()
    );
    assert!(
        e.contains("file-000.mp4") && e.contains("does not exist"),
        "{e}"
    );
    // Unknown feature and out-of-range frame are errors too.
    assert!(ds.image("observation.images.nope", 0).is_err());
    assert!(ds.image("observation.images.image", 1000).is_err());
}

#[test]
fn corrupt_png_bytes_name_the_file_and_frame() {
    use arrow::array::{Array, ArrayRef, BinaryArray, StringArray, StructArray};
    use arrow::datatypes::{DataType, Field};
    use arrow::record_batch::RecordBatch;
    use std::sync::Arc;

    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    common::write_synthetic(&root, &[3, 2], 8, false, 4, 1000, 5);
    let path = root.join("data/chunk-000/file-000.parquet");
    let file = std::fs::File::open(&path).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap();
    let batches: Vec<RecordBatch> = reader.map(|b| b.unwrap()).collect();
    let b = &batches[0];
    let schema = b.schema();
    let idx = schema.index_of("observation.images.image").unwrap();
    let n = b.num_rows();
    let garbage: Vec<&[u8]> = (0..n).map(|_| b"\x89PNG garbage".as_slice()).collect();
    let st = StructArray::from(vec![
        (
            Arc::new(Field::new("bytes", DataType::Binary, true)),
            Arc::new(BinaryArray::from(garbage)) as ArrayRef,
        ),
        (
            Arc::new(Field::new("path", DataType::Utf8, true)),
            Arc::new(StringArray::from(vec!["x.png"; n])) as ArrayRef,
        ),
    ]);
    let mut cols: Vec<ArrayRef> = b.columns().to_vec();
    assert_eq!(cols[idx].data_type(), st.data_type());
    cols[idx] = Arc::new(st);
    let nb = RecordBatch::try_new(schema.clone(), cols).unwrap();
    let out = std::fs::File::create(&path).unwrap();
    let mut w = parquet::arrow::ArrowWriter::try_new(out, schema, None).unwrap();
    w.write(&nb).unwrap();
    w.close().unwrap();

    let ds = LeRobotDataset::open(&root).unwrap();
    let e = format!("{:#}", ds.image("observation.images.image", 2).unwrap_err());
    assert!(
        e.contains("file-000.parquet") && e.contains("frame 2"),
        "{e}"
    );
    // The other camera still decodes.
    assert!(ds.image("observation.images.wrist_image", 2).is_ok());
}

#[test]
fn image_size_other_than_info_json_is_refused_on_open() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    common::write_synthetic(&root, &[3, 2], 32, false, 4, 1000, 5);
    let info = root.join("meta/info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info).unwrap()).unwrap();
    v["features"]["observation.images.image"]["shape"] = serde_json::json!([64, 64, 3]);
    std::fs::write(&info, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    let e = open_err(&root);
    assert!(
        e.contains("observation.images.image")
            && e.contains("32x32")
            && e.contains("64x64")
            && e.contains("info.json"),
        "{e}"
    );
}
