//! The CDR encoding of each message type: byte-exact against an implementation nobody here
//! wrote (the bytes below are rosbags 0.11.9's `serialize_cdr` of the same messages), and a
//! round trip over arbitrary values; truncated or malformed data is an error, never a panic.

use proptest::prelude::*;
use vs_bag::cdr::CdrReader;
use vs_bag::msg::RegionOfInterest;
use vs_bag::{
    CameraInfo, CdrError, CompressedImage, Header, Image, PoseStamped, Quaternion, RosMessage,
    Time, TwistStamped, Vector3,
};

fn hex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

fn header(sec: i32, nanosec: u32, frame: &str) -> Header {
    Header {
        stamp: Time { sec, nanosec },
        frame_id: frame.into(),
    }
}

/// Encodes to `bytes` exactly, and decodes back to the same value.
fn golden<M: RosMessage + PartialEq + std::fmt::Debug>(m: &M, bytes: &str) {
    let want = hex(bytes);
    assert_eq!(m.to_cdr(), want, "{} encoding", M::TYPE);
    assert_eq!(&M::from_cdr(&want).unwrap(), m, "{} decoding", M::TYPE);
}

#[test]
fn twist_stamped_matches_rosbags() {
    let m = TwistStamped {
        header: header(3, 500, "base_link"),
        linear: Vector3 {
            x: 1.5,
            y: -2.0,
            z: 0.25,
        },
        angular: Vector3 {
            x: 0.0,
            y: 0.0,
            z: 0.785,
        },
    };
    golden(&m, "0001000003000000f40100000a000000626173655f6c696e6b000000000000000000f83f00000000000000c0000000000000d03f000000000000000000000000000000001f85eb51b81ee93f");
}

#[test]
fn camera_info_matches_rosbags() {
    let mut m = CameraInfo::pinhole(header(1, 2, "cam"), 128, 128, 277.0, 277.0, 64.0, 64.0);
    m.roi = RegionOfInterest {
        x_offset: 1,
        y_offset: 2,
        height: 3,
        width: 4,
        do_rectify: true,
    };
    golden(&m, "0001000001000000020000000400000063616d0080000000800000000a000000706c756d625f626f6200000005000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000005071400000000000000000000000000000504000000000000000000000000000507140000000000000504000000000000000000000000000000000000000000000f03f000000000000f03f000000000000000000000000000000000000000000000000000000000000f03f000000000000000000000000000000000000000000000000000000000000f03f0000000000507140000000000000000000000000000050400000000000000000000000000000000000000000005071400000000000005040000000000000000000000000000000000000000000000000000000000000f03f000000000000000000000000000000000100000002000000030000000400000001");
}

#[test]
fn image_matches_rosbags() {
    let m = Image {
        header: header(7, 8, "cam"),
        height: 1,
        width: 2,
        encoding: "bgr8".into(),
        is_bigendian: 0,
        step: 6,
        data: (0..6).collect(),
    };
    golden(&m, "0001000007000000080000000400000063616d0001000000020000000500000062677238000000000600000006000000000102030405");
}

#[test]
fn pose_stamped_matches_rosbags() {
    let m = PoseStamped {
        header: header(0, 100_000_000, "world"),
        position: Vector3 {
            x: 1.0,
            y: 2.0,
            z: 3.0,
        },
        orientation: Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.5,
            w: 0.75,
        },
    };
    golden(&m, "000100000000000000e1f50506000000776f726c6400000000000000000000000000f03f0000000000000040000000000000084000000000000000000000000000000000000000000000e03f000000000000e83f");
}

#[test]
fn compressed_image_matches_rosbags_in_both_byte_orders() {
    let m = CompressedImage {
        header: header(1, 0, ""),
        format: "png".into(),
        data: vec![1, 2, 3],
    };
    golden(
        &m,
        "000100000100000000000000010000000000000004000000706e670003000000010203",
    );
    // Big-endian CDR (00 00 header) decodes too.
    let be = hex("000000000000000100000000000000010000000000000004706e670000000003010203");
    assert_eq!(CompressedImage::from_cdr(&be).unwrap(), m);
}

#[test]
fn bad_data_is_an_error() {
    let good = TwistStamped::default().to_cdr();
    for n in 0..good.len() {
        assert!(
            TwistStamped::from_cdr(&good[..n]).is_err(),
            "{n} bytes decoded"
        );
    }
    assert!(matches!(
        TwistStamped::from_cdr(&[0x07, 0x01, 0, 0, 0, 0, 0, 0]),
        Err(CdrError::Header(_))
    ));
    // A sequence count larger than the data is refused before it allocates.
    let mut huge = hex("00010000");
    huge.extend_from_slice(&u32::MAX.to_le_bytes());
    assert!(CdrReader::new(&huge).unwrap().f64_seq("d").is_err());
    assert!(CdrReader::new(&huge).unwrap().bytes("data").is_err());
    // A string that is not UTF-8.
    let mut s = hex("00010000");
    s.extend_from_slice(&2u32.to_le_bytes());
    s.extend_from_slice(&[0xff, 0]);
    assert!(matches!(
        CdrReader::new(&s).unwrap().string("frame_id"),
        Err(CdrError::Utf8 { .. })
    ));
}

#[test]
fn time_from_and_to_nanoseconds() {
    let t = Time::from_nanos(12_300_000_001);
    assert_eq!(
        t,
        Time {
            sec: 12,
            nanosec: 300_000_001
        }
    );
    assert_eq!(t.as_nanos(), 12_300_000_001);
}

fn arb_header() -> impl Strategy<Value = Header> {
    (any::<i32>(), 0u32..1_000_000_000, "[a-z_/]{0,12}").prop_map(|(sec, nanosec, f)| Header {
        stamp: Time { sec, nanosec },
        frame_id: f,
    })
}

fn finite() -> impl Strategy<Value = f64> {
    -1e9f64..1e9
}

proptest! {
    #[test]
    fn image_round_trip(h in arb_header(), w in 0u32..5, rows in 0u32..5, enc in "[a-z0-9]{0,8}", data in proptest::collection::vec(any::<u8>(), 0..64), be in 0u8..2) {
        let m = Image { header: h, height: rows, width: w, encoding: enc, is_bigendian: be, step: 3 * w, data };
        prop_assert_eq!(Image::from_cdr(&m.to_cdr()).unwrap(), m);
    }

    #[test]
    fn compressed_round_trip(h in arb_header(), f in "[a-z; ]{0,20}", data in proptest::collection::vec(any::<u8>(), 0..64)) {
        let m = CompressedImage { header: h, format: f, data };
        prop_assert_eq!(CompressedImage::from_cdr(&m.to_cdr()).unwrap(), m);
    }

    #[test]
    fn camera_info_round_trip(h in arb_header(), w in any::<u32>(), ht in any::<u32>(), d in proptest::collection::vec(finite(), 0..8), k in proptest::array::uniform9(finite()), p in proptest::array::uniform12(finite()), rect in any::<bool>()) {
        let mut m = CameraInfo::pinhole(h, w, ht, 1.0, 2.0, 3.0, 4.0);
        m.d = d;
        m.k = k;
        m.p = p;
        m.roi.do_rectify = rect;
        m.binning_x = w / 3;
        prop_assert_eq!(CameraInfo::from_cdr(&m.to_cdr()).unwrap(), m);
    }

    #[test]
    fn twist_and_pose_round_trip(h in arb_header(), v in proptest::array::uniform6(finite()), q in proptest::array::uniform4(finite())) {
        let t = TwistStamped { header: h.clone(), linear: Vector3 { x: v[0], y: v[1], z: v[2] }, angular: Vector3 { x: v[3], y: v[4], z: v[5] } };
        prop_assert_eq!(TwistStamped::from_cdr(&t.to_cdr()).unwrap(), t);
        let p = PoseStamped { header: h, position: Vector3 { x: v[0], y: v[1], z: v[2] }, orientation: Quaternion { x: q[0], y: q[1], z: q[2], w: q[3] } };
        prop_assert_eq!(PoseStamped::from_cdr(&p.to_cdr()).unwrap(), p);
    }

    #[test]
    fn garbage_never_panics(data in proptest::collection::vec(any::<u8>(), 0..200)) {
        let _ = Image::from_cdr(&data);
        let _ = CompressedImage::from_cdr(&data);
        let _ = CameraInfo::from_cdr(&data);
        let _ = TwistStamped::from_cdr(&data);
        let _ = PoseStamped::from_cdr(&data);
    }
}
