//! Quaternion compression to 32 bits ("smallest three"), as the firmware does it.
//!
//! Source: crazyflie-firmware: src/modules/interface/quatcompress.h (cflib: utils/encoding.py and
//! crazyflie_cpp use the same scheme). Used by the full-state setpoint (port 7 type 6) and the
//! packed external pose (port 6 ch 1 type 9).
//!
//! Layout: bits 31-30 hold the index of the largest-magnitude component; below it three 10-bit
//! groups, one per remaining component in ascending index order (lowest index in the highest
//! group), each a sign bit and a 9-bit magnitude in units of (1/√2)/511. The largest component is
//! sent implicitly positive (q and -q are the same rotation) and rebuilt from the unit norm.
//!
//! Quaternions are `[x, y, z, w]` (vector part first, as on the wire).

use std::f32::consts::FRAC_1_SQRT_2;

/// Largest 9-bit magnitude.
const MAG_MAX: u32 = (1 << 9) - 1;

/// Compress a unit quaternion `[x, y, z, w]`.
///
/// Follows the firmware bit for bit for normalised input, computing in `f32` like the C code.
/// Deviation for inputs the firmware does not expect: a magnitude above 511 (possible only for a
/// non-normalised quaternion) is clamped instead of overflowing into the sign bit, and NaN
/// components compress as magnitude 0.
pub fn compress(q: [f32; 4]) -> u32 {
    let mut largest = 0usize;
    for i in 1..4 {
        // Strict comparison: the first index wins a tie, as in the firmware.
        if q[i].abs() > q[largest].abs() {
            largest = i;
        }
    }
    let negate = q[largest] < 0.0;
    let mut comp = largest as u32;
    for (i, &v) in q.iter().enumerate() {
        if i == largest {
            continue;
        }
        let negbit = u32::from((v < 0.0) ^ negate);
        // `as u32` truncates like the C float-to-unsigned conversion and saturates NaN to 0.
        let mag = ((MAG_MAX as f32) * (v.abs() / FRAC_1_SQRT_2) + 0.5) as u32;
        comp = (comp << 10) | (negbit << 9) | mag.min(MAG_MAX);
    }
    comp
}

/// Decompress to a unit quaternion `[x, y, z, w]` with the largest component non-negative.
///
/// Every `u32` decodes. Deviation from the firmware: a bit pattern whose three small components
/// already have a squared norm above 1 (never produced by [`compress`]) yields 0 for the largest
/// component instead of NaN.
pub fn decompress(comp: u32) -> [f32; 4] {
    let largest = (comp >> 30) as usize;
    let mut rest = comp;
    let mut q = [0.0f32; 4];
    let mut sum_squares = 0.0f32;
    for i in (0..4).rev() {
        if i == largest {
            continue;
        }
        let mag = rest & MAG_MAX;
        let negbit = (rest >> 9) & 1;
        rest >>= 10;
        let v = FRAC_1_SQRT_2 * (mag as f32) / (MAG_MAX as f32);
        q[i] = if negbit == 1 { -v } else { v };
        sum_squares += q[i] * q[i];
    }
    q[largest] = (1.0 - sum_squares).max(0.0).sqrt();
    q
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const H: f32 = FRAC_1_SQRT_2;

    #[test]
    fn vectors_9_2_34() {
        assert_eq!(compress([0.0, 0.0, 0.0, 1.0]), 0xC000_0000);
        assert_eq!(compress([0.0, 0.0, H, H]), 0x8000_01FF);
        assert_eq!(compress([0.5, 0.5, 0.5, 0.5]), 0x1695_A569);
        assert_eq!(compress([0.1, -0.2, 0.3, -0.927]), 0xE482_46D9);
    }

    #[test]
    fn tie_goes_to_first_index_and_sign_is_folded() {
        // z and w tie: index 2 is "largest", so bits 31-30 = 2.
        assert_eq!(compress([0.0, 0.0, H, H]) >> 30, 2);
        // A negative largest component flips every sign bit, zeros included (as the
        // firmware and cflib do): -identity is not bit-identical to identity.
        assert_eq!(compress([0.0, 0.0, 0.0, -1.0]), 0xE008_0200);
        assert_eq!(decompress(0xE008_0200)[3], 1.0);
        // -q compresses like q.
        assert_eq!(
            compress([-0.1, 0.2, -0.3, 0.927]),
            compress([0.1, -0.2, 0.3, -0.927])
        );
    }

    #[test]
    fn decompress_identity_and_garbage() {
        assert_eq!(decompress(0xC000_0000), [0.0, 0.0, 0.0, 1.0]);
        let q = decompress(0x8000_01FF);
        assert!((q[2] - H).abs() < 1e-3 && (q[3] - H).abs() < 1e-3);
        // All three small components at full magnitude: squared norm 1.5, no NaN.
        let q = decompress(0x3FFF_FFFF);
        assert!(q.iter().all(|v| v.is_finite()));
        assert_eq!(q[0], 0.0);
    }

    fn unit_quat() -> impl Strategy<Value = [f32; 4]> {
        prop::array::uniform4(-1.0f32..1.0).prop_filter_map("non-degenerate", |v| {
            let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            (n > 1e-3).then(|| [v[0] / n, v[1] / n, v[2] / n, v[3] / n])
        })
    }

    proptest! {
        #[test]
        fn round_trip_same_rotation(q in unit_quat()) {
            let d = decompress(compress(q));
            // Same rotation: |<q, d>| close to 1 (q and -q are equivalent).
            let dot: f32 = q.iter().zip(d.iter()).map(|(a, b)| a * b).sum();
            prop_assert!(dot.abs() > 0.999, "q {:?} d {:?} dot {}", q, d, dot);
            // Each small component within one quantisation step.
            let sign = if dot < 0.0 { -1.0 } else { 1.0 };
            for i in 0..4 {
                prop_assert!((q[i] - sign * d[i]).abs() < 2e-3, "component {}", i);
            }
        }

        #[test]
        fn decompress_any_is_finite(c in any::<u32>()) {
            let q = decompress(c);
            prop_assert!(q.iter().all(|v| v.is_finite()));
        }
    }
}
