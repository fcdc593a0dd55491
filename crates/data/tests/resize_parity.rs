//! The resampler that fits camera frames to the dataset's size against Pillow's BILINEAR,
//! the filter torchvision and LeRobot apply to PIL images (`scripts/make_resize_goldens.py`
//! wrote the goldens): within one level of every channel, where Pillow's fixed-point
//! arithmetic rounds differently from ours.

use serde::Deserialize;
use sparkvla_data::codec::Rgb8Image;

#[derive(Deserialize)]
struct Case {
    width: u32,
    height: u32,
    rgb: Vec<u8>,
    out_width: u32,
    out_height: u32,
    expected: Vec<u8>,
}

#[test]
fn resizing_matches_pillows_bilinear_within_one_level() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/goldens/resize.json");
    let cases: Vec<Case> = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    assert_eq!(cases.len(), 5);
    for case in cases {
        let label = format!("{}×{} → {}×{}", case.width, case.height, case.out_width, case.out_height);
        let resized = Rgb8Image::new(case.width, case.height, case.rgb)
            .unwrap()
            .resized(case.out_width, case.out_height);
        assert_eq!(resized.rgb.len(), case.expected.len(), "{label}");
        let off: Vec<u8> = resized.rgb.iter().zip(&case.expected).map(|(a, b)| a.abs_diff(*b)).collect();
        let worst = *off.iter().max().unwrap();
        assert!(worst <= 1, "{label}: off by {worst}");
        // Mostly exact: a systematic shift of half a pixel would be off by more than this.
        let exact = off.iter().filter(|&&d| d == 0).count() as f64 / off.len() as f64;
        assert!(exact > 0.6, "{label}: only {:.0} % of the values equal Pillow's", exact * 100.0);
    }
}
