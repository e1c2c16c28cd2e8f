use std::io::Write as _;

use super::*;

/// The voxels of the 4 x 3 x 2 test volume: 0, 1, ..., 23 in file order.
fn ramp() -> Vec<f32> {
    (0..24).map(|v| v as f32).collect()
}

fn shorts(values: &[f32], big_endian: bool) -> Vec<u8> {
    values
        .iter()
        .flat_map(|&v| {
            let v = v as i16;
            if big_endian {
                v.to_be_bytes()
            } else {
                v.to_le_bytes()
            }
        })
        .collect()
}

fn zlib(bytes: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

/// The header ITK (SimpleITK 2.5) writes for a 4 x 3 x 2 short volume, spacing 0.5, 1, 2,
/// origin (10, 20, 30), its i axis along +y and its j axis along -x.
fn itk_metaio(compressed: &[u8]) -> Vec<u8> {
    let mut bytes = format!(
        "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\n\
         CompressedData = True\nCompressedDataSize = {}\nTransformMatrix = 0 1 0 -1 0 0 0 0 1\n\
         Offset = 10 20 30\nCenterOfRotation = 0 0 0\nAnatomicalOrientation = ALI\n\
         ElementSpacing = 0.5 1 2\nDimSize = 4 3 2\nElementType = MET_SHORT\nElementDataFile = LOCAL\n",
        compressed.len()
    )
    .into_bytes();
    bytes.extend_from_slice(compressed);
    bytes
}

/// The same volume as ITK writes it in NRRD.
fn itk_nrrd(space: &str, directions: &str, origin: &str) -> Vec<u8> {
    let mut bytes = format!(
        "NRRD0004\n# Complete NRRD file format specification at:\n\
         # http://teem.sourceforge.net/nrrd/format.html\ntype: short\ndimension: 3\n\
         space: {space}\nsizes: 4 3 2\nspace directions: {directions}\n\
         kinds: domain domain domain\nendian: little\nencoding: gzip\nspace origin: {origin}\n\n"
    )
    .into_bytes();
    bytes.extend_from_slice(&gzip(&shorts(&ramp(), false)));
    bytes
}

#[test]
fn an_itk_metaio_volume_places_its_voxels_as_itk_does() {
    let volume = Volume::parse(&itk_metaio(&zlib(&shorts(&ramp(), false))), None).unwrap();
    assert_eq!(volume.size(), [4, 3, 2]);
    assert_eq!(volume.voxels(), ramp().as_slice());
    // What SimpleITK's TransformIndexToPhysicalPoint says for this image.
    assert_eq!(
        volume.physical_of([1.0, 0.0, 0.0]),
        Point3::new(10.0, 20.5, 30.0)
    );
    assert_eq!(
        volume.physical_of([0.0, 1.0, 0.0]),
        Point3::new(9.0, 20.0, 30.0)
    );
    assert_eq!(
        volume.physical_of([0.0, 0.0, 1.0]),
        Point3::new(10.0, 20.0, 32.0)
    );
    assert_eq!(volume.voxel(1, 2, 1), Some(21.0));
    assert_eq!(volume.value_at([8.0, 20.5, 32.0]), Some(21.0));
    assert_eq!(volume.index_of([8.0, 20.5, 32.0]), [1.0, 2.0, 1.0]);
    let (min, max) = volume.bounds_mm();
    assert_eq!((min, max), ([8.0, 20.0, 30.0], [10.0, 21.5, 32.0]));
    // Written again: the same header keys ITK writes, and the same volume.
    let written = volume.to_metaio();
    let text = String::from_utf8_lossy(&written[..written.len().min(400)]);
    for line in [
        "TransformMatrix = 0 1 0 -1 0 0 0 0 1\n",
        "Offset = 10 20 30\n",
        "AnatomicalOrientation = ALI\n",
        "ElementSpacing = 0.5 1 2\n",
        "ElementType = MET_SHORT\n",
    ] {
        assert!(text.contains(line), "{line:?} in {text}");
    }
    assert_eq!(Volume::parse(&written, None).unwrap(), volume);
}

#[test]
fn nrrd_in_lps_and_ras_reads_as_the_same_lps_volume() {
    let metaio = Volume::parse(&itk_metaio(&zlib(&shorts(&ramp(), false))), None).unwrap();
    let lps = itk_nrrd(
        "left-posterior-superior",
        "(0,0.5,0) (-1,0,0) (0,0,2)",
        "(10,20,30)",
    );
    assert_eq!(Volume::parse(&lps, None).unwrap(), metaio);
    // The same voxels in RAS coordinates: x and y negated.
    let ras = itk_nrrd(
        "right-anterior-superior",
        "(-0,-0.5,0) (1,-0,0) (0,0,2)",
        "(-10,-20,30)",
    );
    assert_eq!(Volume::parse(&ras, None).unwrap(), metaio);
}

#[test]
fn detached_data_big_endian_and_other_element_types_read() {
    let dir = std::env::temp_dir().join(format!("posebus-volume-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("ramp.raw"), shorts(&ramp(), true)).unwrap();
    std::fs::write(
        dir.join("ramp.mhd"),
        "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = True\n\
         CompressedData = False\nDimSize = 4 3 2\nElementType = MET_SHORT\nElementDataFile = ramp.raw\n",
    )
    .unwrap();
    let volume = Volume::read(dir.join("ramp.mhd")).unwrap();
    assert_eq!(volume.voxels(), ramp().as_slice());
    assert_eq!(volume.spacing_mm(), [1.0; 3]);
    // A NRRD header with its data beside it, floats, spacings instead of directions.
    let floats: Vec<u8> = ramp()
        .iter()
        .flat_map(|v| (v * 0.5).to_le_bytes())
        .collect();
    std::fs::write(dir.join("ramp.f32"), floats).unwrap();
    std::fs::write(
        dir.join("ramp.nhdr"),
        "NRRD0005\ntype: float\ndimension: 3\nsizes: 4 3 2\nspacings: 2 2 3\nendian: little\n\
         encoding: raw\ndata file: ramp.f32\n",
    )
    .unwrap();
    let volume = Volume::read(dir.join("ramp.nhdr")).unwrap();
    assert_eq!(volume.voxel(3, 2, 1), Some(11.5));
    assert_eq!(volume.spacing_mm(), [2.0, 2.0, 3.0]);
    let _ = std::fs::remove_dir_all(&dir);
    // Unsigned bytes, uncompressed, after the header.
    let mut bytes =
        b"NDims = 3\nDimSize = 4 3 2\nElementType = MET_UCHAR\nElementDataFile = LOCAL\n".to_vec();
    bytes.extend((0..24u8).map(|v| 255 - v));
    assert_eq!(
        Volume::parse(&bytes, None).unwrap().voxel(0, 0, 0),
        Some(255.0)
    );
}

#[test]
fn a_float_volume_is_written_as_floats() {
    let voxels: Vec<f32> = ramp().iter().map(|v| v * 0.25 - 1.0).collect();
    let volume = Volume::new([4, 3, 2], [1.0; 3], [0.0; 3], voxels).unwrap();
    let bytes = volume.to_metaio();
    assert!(String::from_utf8_lossy(&bytes).contains("ElementType = MET_FLOAT"));
    assert_eq!(Volume::parse(&bytes, None).unwrap(), volume);
}

#[test]
fn bad_volumes_are_refused_saying_what_is_wrong() {
    let good = itk_metaio(&zlib(&shorts(&ramp(), false)));
    // The header edited, the voxel data kept as it is.
    let data_at = good
        .windows(24)
        .position(|w| w == b"ElementDataFile = LOCAL\n")
        .unwrap()
        + 24;
    let edited = |from: &str, to: &str| {
        let header = std::str::from_utf8(&good[..data_at])
            .unwrap()
            .replace(from, to);
        [header.as_bytes(), &good[data_at..]].concat()
    };
    let cut = &good[..good.len() - 5];
    let nan: Vec<u8> = {
        let mut b =
            b"NDims = 3\nDimSize = 4 3 2\nElementType = MET_FLOAT\nElementDataFile = LOCAL\n"
                .to_vec();
        for v in 0..24 {
            b.extend_from_slice(&(if v == 7 { f32::NAN } else { 1.0 }).to_le_bytes());
        }
        b
    };
    let mut corrupt = good.clone();
    let n = corrupt.len();
    corrupt[n - 2] ^= 0xff; // in the Adler-32 checksum
    let short_raw =
        b"NDims = 3\nDimSize = 4 3 2\nElementType = MET_SHORT\nElementDataFile = LOCAL\n\0\0\0\0";
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (cut.to_vec(), "but only 37 bytes follow the header"),
        (itk_metaio(&zlib(&shorts(&ramp()[..20], false))), "shorter than the 48 bytes"),
        (itk_metaio(&zlib(&shorts(&[ramp(), ramp()].concat(), false))), "longer than the 48 bytes"),
        (corrupt, "corrupt"),
        (nan, "not a finite number"),
        (short_raw.to_vec(), "4 bytes of voxel data where 4 x 3 x 2 voxels of 2 bytes need 48"),
        (edited("NDims = 3", "NDims = 2"), "not a 3-D volume"),
        (edited("MET_SHORT", "MET_LONG_LONG"), "ElementType = MET_LONG_LONG"),
        (edited("DimSize = 4 3 2\n", ""), "no DimSize"),
        (edited("Offset = 10 20 30", "Offset = 10 x 30"), "line 8: Offset"),
        (edited("DimSize = 4 3 2", "DimSize = 4 0 2"), "has no voxels"),
        (
            edited("DimSize = 4 3 2", "DimSize = 100000 100000 100000"),
            "more than",
        ),
        (
            edited("0 1 0 -1 0 0 0 0 1", "0 2 0 -1 0 0 0 0 1"),
            "not orthonormal",
        ),
        (b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 3 2\nencoding: raw\n\n".to_vec(), "no endian"),
        (b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 3 2\nendian: little\nencoding: bzip2\n\n".to_vec(), "encoding: bzip2"),
        (itk_nrrd("scanner-xyz", "(1,0,0) (0,1,0) (0,0,1)", "(0,0,0)"), "space: scanner-xyz"),
    ];
    for (bytes, expected) in cases {
        let err = Volume::parse(&bytes, None).expect_err(expected).to_string();
        assert!(err.contains(expected), "{expected:?}: {err}");
    }
    let err = Volume::read("/nonexistent/ct.mha").unwrap_err().to_string();
    assert!(err.contains("/nonexistent/ct.mha"), "{err}");
}

#[test]
fn trilinear_sampling_and_the_intensity_percentiles() {
    let volume = Volume::new([4, 3, 2], [1.0; 3], [0.0; 3], ramp()).unwrap();
    // The ramp is linear in i, j and k: interpolation gives the linear value.
    let linear = |p: [f64; 3]| (p[0] + 4.0 * p[1] + 12.0 * p[2]) as f32;
    for p in [
        [0.5, 0.5, 0.5],
        [2.9, 1.1, 0.25],
        [3.0, 2.0, 1.0],
        [0.0, 0.0, 0.0],
    ] {
        let v = volume.value_at(p).unwrap();
        assert!((v - linear(p)).abs() < 1e-4, "{p:?}: {v}");
    }
    assert_eq!(volume.value_at([-0.1, 0.0, 0.0]), None);
    assert_eq!(volume.value_at([3.0, 2.0, 1.01]), None);
    assert!((volume.percentile(0.5) - 11.0).abs() < 0.1);
    assert_eq!(volume.percentile(0.0), 0.0);
    assert!((volume.percentile(1.0) - 23.0).abs() < 0.01);
    // One voxel thick: still sampled on its plane.
    let flat = Volume::new([2, 2, 1], [1.0; 3], [0.0; 3], vec![0.0, 1.0, 2.0, 3.0]).unwrap();
    assert_eq!(flat.value_at([0.5, 0.5, 0.0]), Some(1.5));
}
