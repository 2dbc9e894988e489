//! A bag written and read back: topics, counts, times, values; camera frames in every
//! supported encoding; and the errors a wrong path, topic, type or encoding gives.

use std::path::PathBuf;

use vs_bag::{
    BagError, BagReader, BagWriter, CameraInfo, CompressedImage, FrameError, Header, Image,
    PoseStamped, TwistStamped, Vector3,
};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vs-bag-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn rgb(w: u32, h: u32, seed: u8) -> Vec<u8> {
    (0..w * h * 3)
        .map(|i| (i as u8).wrapping_mul(7).wrapping_add(seed))
        .collect()
}

#[test]
fn write_then_read_every_topic() {
    let dir = scratch("rt");
    let mut w = BagWriter::create(&dir).unwrap();
    let img = w.add_topic::<Image>("/camera/image_raw").unwrap();
    let info = w.add_topic::<CameraInfo>("/camera/camera_info").unwrap();
    let cmd = w.add_topic::<TwistStamped>("/vservo/cmd_vel").unwrap();
    let pose = w.add_topic::<PoseStamped>("/quad/pose").unwrap();
    for t in 0..30u64 {
        let ns = t * 100_000_000;
        let h = Header::new(ns, "camera");
        w.write(img, ns, &Image::rgb8(h.clone(), 4, 3, rgb(4, 3, t as u8)))
            .unwrap();
        w.write(
            info,
            ns,
            &CameraInfo::pinhole(h, 4, 3, 277.0, 277.0, 2.0, 1.5),
        )
        .unwrap();
        let mut p = PoseStamped {
            header: Header::new(ns, "world"),
            ..PoseStamped::default()
        };
        p.position.x = t as f64;
        w.write(pose, ns, &p).unwrap();
        if t > 0 {
            let c = TwistStamped {
                header: Header::new(ns - 100_000_000, "base_link"),
                linear: Vector3 {
                    x: t as f64 * 0.5,
                    y: 0.0,
                    z: -1.0,
                },
                ..TwistStamped::default()
            };
            w.write(cmd, ns - 100_000_000, &c).unwrap();
        }
    }
    let out = w.finish().unwrap();
    assert_eq!(out, dir);
    let meta = std::fs::read_to_string(dir.join("metadata.yaml")).unwrap();
    assert!(meta.contains("storage_identifier: mcap"), "{meta}");
    assert!(meta.contains("message_count: 119"), "{meta}");
    assert!(dir
        .join(format!("vs-bag-{}-rt_0.mcap", std::process::id()))
        .is_file());

    for path in [
        dir.clone(),
        dir.join(format!("vs-bag-{}-rt_0.mcap", std::process::id())),
    ] {
        let r = BagReader::open(&path).unwrap();
        let names: Vec<_> = r.topics().iter().map(|t| t.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "/camera/image_raw",
                "/camera/camera_info",
                "/vservo/cmd_vel",
                "/quad/pose"
            ]
        );
        assert_eq!(r.topic("/vservo/cmd_vel").unwrap().count, Some(29));
        assert_eq!(
            r.topic("/camera/image_raw").unwrap().type_name,
            "sensor_msgs/msg/Image"
        );
        let frames: Vec<_> = r
            .camera_frames("/camera/image_raw")
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(frames.len(), 30);
        for (t, f) in frames.iter().enumerate() {
            assert_eq!(f.log_time, t as u64 * 100_000_000);
            assert_eq!(f.header.stamp.as_nanos(), f.log_time);
            assert_eq!((f.frame.width, f.frame.height), (4, 3));
            assert_eq!(f.frame.rgb, rgb(4, 3, t as u8));
        }
        let cmds: Vec<(u64, TwistStamped)> = r
            .read("/vservo/cmd_vel")
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(cmds.len(), 29);
        assert_eq!(cmds[3].1.linear.x, 2.0);
        assert_eq!(cmds[3].0, 300_000_000);
        let infos: Vec<(u64, CameraInfo)> = r
            .read("/camera/camera_info")
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(infos[0].1.k[0], 277.0);
        // The wrong type and an unknown topic are errors that say what there is.
        let e = r.read::<TwistStamped>("/quad/pose").err().unwrap();
        assert!(matches!(e, BagError::TopicType { .. }), "{e}");
        let e = r.camera_frames("/quad/pose").err().unwrap().to_string();
        assert!(e.contains("geometry_msgs/msg/PoseStamped"), "{e}");
        let e = r.camera_frames("/nope").err().unwrap().to_string();
        assert!(
            e.contains("no topic \"/nope\"") && e.contains("/camera/image_raw"),
            "{e}"
        );
    }
    // Writing over it is refused.
    assert!(matches!(
        BagWriter::create(&dir),
        Err(BagError::Exists { .. })
    ));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn not_a_bag() {
    let dir = scratch("nb");
    std::fs::create_dir_all(&dir).unwrap();
    let e = BagReader::open(&dir).err().unwrap().to_string();
    assert!(
        e.contains("not a ROS 2 bag") && e.contains("metadata.yaml"),
        "{e}"
    );
    let f = dir.join("x.mcap");
    std::fs::write(&f, b"hello, not an mcap file").unwrap();
    let e = BagReader::open(&f).err().unwrap().to_string();
    assert!(e.contains("not an MCAP file"), "{e}");
    std::fs::write(
        dir.join("metadata.yaml"),
        "rosbag2_bagfile_information:\n  storage_identifier: sqlite3\n",
    )
    .unwrap();
    let e = BagReader::open(&dir).err().unwrap().to_string();
    assert!(e.contains("sqlite3"), "{e}");
    let e = BagReader::open(&dir.join("missing"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("missing"), "{e}");
    assert!(matches!(
        BagWriter::create(&scratch("tn"))
            .unwrap()
            .add_topic::<Image>("camera"),
        Err(BagError::TopicName { .. })
    ));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn camera_encodings() {
    let (w, h) = (5u32, 2u32);
    let px = rgb(w, h, 3);
    let hd = Header::new(0, "c");
    let as_rgb = |m: &Image| m.to_rgb8().unwrap().rgb;
    assert_eq!(as_rgb(&Image::rgb8(hd.clone(), w, h, px.clone())), px);
    // bgr8 with a padded row (step > 3 w).
    let step = 3 * w + 2;
    let mut bgr = vec![0u8; (step * h) as usize];
    for y in 0..h as usize {
        for x in 0..w as usize {
            let s = &px[(y * w as usize + x) * 3..][..3];
            let o = y * step as usize + 3 * x;
            bgr[o..o + 3].copy_from_slice(&[s[2], s[1], s[0]]);
        }
    }
    let m = Image {
        header: hd.clone(),
        height: h,
        width: w,
        encoding: "bgr8".into(),
        is_bigendian: 0,
        step,
        data: bgr,
    };
    assert_eq!(as_rgb(&m), px);
    let grey: Vec<u8> = (0..w * h).map(|i| i as u8 * 9).collect();
    let m = Image {
        encoding: "mono8".into(),
        step: w,
        data: grey.clone(),
        ..m
    };
    let g = as_rgb(&m);
    assert!(g.chunks(3).zip(&grey).all(|(p, &v)| p == [v, v, v]));
    // Errors: encoding, size.
    let e = Image {
        encoding: "16UC1".into(),
        ..m.clone()
    }
    .to_rgb8()
    .unwrap_err();
    assert!(matches!(e, FrameError::Encoding { .. }), "{e}");
    assert!(e.to_string().contains("rgb8, bgr8, mono8"), "{e}");
    let e = Image {
        data: vec![0; 3],
        ..m.clone()
    }
    .to_rgb8()
    .unwrap_err();
    assert!(matches!(e, FrameError::Size { .. }), "{e}");
    // PNG (lossless) and JPEG.
    let img = image::RgbImage::from_raw(w, h, px.clone()).unwrap();
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let c = CompressedImage {
        header: hd.clone(),
        format: "rgb8; png compressed rgb8".into(),
        data: png,
    };
    assert_eq!(c.to_rgb8().unwrap().rgb, px);
    let mut jpg = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut jpg),
        image::ImageFormat::Jpeg,
    )
    .unwrap();
    let c = CompressedImage {
        format: "jpeg".into(),
        data: jpg,
        ..c
    };
    assert_eq!(c.to_rgb8().unwrap().width, w);
    let e = CompressedImage {
        format: "tiff".into(),
        ..c.clone()
    }
    .to_rgb8()
    .unwrap_err();
    assert!(e.to_string().contains("tiff"), "{e}");
    let e = CompressedImage {
        data: vec![1, 2, 3],
        ..c
    }
    .to_rgb8()
    .unwrap_err();
    assert!(matches!(e, FrameError::Codec { .. }), "{e}");
}
