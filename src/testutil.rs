//! Helpers of the unit tests.

/// Marsaglia's xorshift64 (shifts 13, 7, 17): deterministic pseudo-random numbers, the
/// same sequence for a seed on every machine.
pub struct XorShift(pub u64);

impl XorShift {
    /// The next 64 bits.
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.0;
        *s ^= *s << 13;
        *s ^= *s >> 7;
        *s ^= *s << 17;
        *s
    }

    /// The next number in [0, 1), from the top 53 bits.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn xorshift_is_marsaglias() {
        // xorshift64 with (13, 7, 17) from 1: its first outputs, worked out apart (in Python).
        let mut r = XorShift(1);
        let first: Vec<u64> = (0..3).map(|_| r.next_u64()).collect();
        assert_eq!(
            first,
            [
                1_082_269_761,
                1_152_992_998_833_853_505,
                11_177_516_664_432_764_457
            ]
        );
        let u = XorShift(7).unit();
        assert!((0.0..1.0).contains(&u));
    }
}
