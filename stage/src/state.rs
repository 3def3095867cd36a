//! A stage's state as bytes, for keyframes.
//!
//! A stage's outputs are a function of its inputs and of the state its
//! `step` carries from call to call: filters, integrators, the path
//! parameter, the last good input it falls back on. Every
//! `[record] keyframe_s` the runtime writes that state into a
//! [`flowbound_messages::Keyframe`] ([`crate::Stage::save_state`]), and
//! `flowbound resim` restores it into a freshly built stage
//! ([`crate::Stage::restore_state`]) to replay a recording from there on —
//! the last minutes of a shift whose start the ring dropped.
//!
//! The format is the stage's own: the values it saves, in order, each as
//! its little-endian bytes (a float's bits, so NaN payloads survive), an
//! `Option` as a tag byte then its value. A stage restores exactly what it
//! saved, in the same order. No allocation: the writer fills a fixed
//! buffer (the keyframe's) and says when it is too small.

use flowbound_messages::{KEYFRAME_FORMAT, Keyframe, Raw, STAGE_NAME_LEN};

use crate::Stage;

/// Writes stage `S`'s keyframe after a call (all but the header, which
/// the caller stamps): its own state, the auxiliary slots the call saw and
/// its outputs; `calls` step records and `out_seqs` messages per output so
/// far. No allocation.
pub fn write_keyframe<S: Stage>(
    kf: &mut Keyframe,
    name: [u8; STAGE_NAME_LEN],
    stage: &S,
    aux: &S::Aux,
    out: &S::Outputs,
    calls: u64,
    out_seqs: [u64; 3],
) -> Result<(), StateError> {
    kf.stage = name;
    kf.calls = calls;
    kf.out_seqs = out_seqs;
    kf.format = KEYFRAME_FORMAT;
    let mut w = StateWriter::new(&mut kf.state);
    stage.save_state(&mut w);
    w.put(aux);
    w.put(out);
    let len = w.finish();
    kf.len = *len.as_ref().unwrap_or(&0) as u32;
    len.map(|_| ())
}

/// Restores stage `S` (just built from the run's configuration) from its
/// keyframe: returns the auxiliary slots and outputs it held.
pub fn read_keyframe<S: Stage>(
    kf: &Keyframe,
    stage: &mut S,
) -> Result<(S::Aux, S::Outputs), StateError> {
    let mut r = StateReader::new(kf.state_bytes());
    stage.restore_state(&mut r)?;
    let aux = r.get()?;
    let out = r.get()?;
    r.finish()?;
    Ok((aux, out))
}

/// A state that does not fit its keyframe, or bytes that are not one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum StateError {
    /// The state needs more than the keyframe holds.
    #[error("the state needs more than the keyframe's {capacity} bytes")]
    Overflow {
        /// The buffer's size.
        capacity: usize,
    },
    /// The bytes end before the state does.
    #[error("the state is cut: {wanted} more byte(s) wanted at byte {at}")]
    Short {
        /// Where the read stopped.
        at: usize,
        /// What it wanted.
        wanted: usize,
    },
    /// Bytes are left over after the state: another stage's, or another
    /// version's.
    #[error("{left} byte(s) left after the state: not this stage's format")]
    Trailing {
        /// How many.
        left: usize,
    },
    /// An option's tag or a flag is neither 0 nor 1.
    #[error("byte {at}: {value} is not a flag (0 or 1)")]
    BadFlag {
        /// Where.
        at: usize,
        /// What it held.
        value: u8,
    },
}

/// Writes a state into a fixed buffer. No allocation.
#[derive(Debug)]
pub struct StateWriter<'a> {
    buf: &'a mut [u8],
    len: usize,
    overflow: bool,
}

impl<'a> StateWriter<'a> {
    /// A writer filling `buf` from its start.
    pub fn new(buf: &'a mut [u8]) -> Self {
        StateWriter {
            buf,
            len: 0,
            overflow: false,
        }
    }

    /// Appends `bytes` (remembering an overflow instead of panicking: the
    /// hot path cannot fail halfway).
    pub fn bytes(&mut self, bytes: &[u8]) {
        let end = self.len + bytes.len();
        if end > self.buf.len() {
            self.overflow = true;
            return;
        }
        self.buf[self.len..end].copy_from_slice(bytes);
        self.len = end;
    }

    /// Appends `value`.
    pub fn put<T: Persist>(&mut self, value: &T) {
        value.save(self);
    }

    /// Appends a message as its bytes.
    pub fn message<T: Raw>(&mut self, m: &T) {
        self.bytes(m.as_bytes());
    }

    /// The bytes written, or the overflow.
    pub fn finish(self) -> Result<usize, StateError> {
        match self.overflow {
            true => Err(StateError::Overflow {
                capacity: self.buf.len(),
            }),
            false => Ok(self.len),
        }
    }
}

/// Reads a state written by [`StateWriter`].
#[derive(Debug)]
pub struct StateReader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> StateReader<'a> {
    /// A reader of `buf`.
    pub fn new(buf: &'a [u8]) -> Self {
        StateReader { buf, pos: 0 }
    }

    /// The next `n` bytes.
    pub fn take(&mut self, n: usize) -> Result<&'a [u8], StateError> {
        let end = self.pos + n;
        if end > self.buf.len() {
            return Err(StateError::Short {
                at: self.pos,
                wanted: end - self.buf.len(),
            });
        }
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    /// The next value.
    pub fn get<T: Persist>(&mut self) -> Result<T, StateError> {
        T::load(self)
    }

    /// Reads the next value into `slot`.
    pub fn into<T: Persist>(&mut self, slot: &mut T) -> Result<(), StateError> {
        *slot = T::load(self)?;
        Ok(())
    }

    /// The next message, as its bytes.
    pub fn message<T: Raw>(&mut self) -> Result<T, StateError> {
        let bytes = self.take(size_of::<T>())?;
        Ok(T::from_bytes(bytes).expect("the length is the type's"))
    }

    /// Checks that the whole state was read.
    pub fn finish(&self) -> Result<(), StateError> {
        match self.buf.len() - self.pos {
            0 => Ok(()),
            left => Err(StateError::Trailing { left }),
        }
    }
}

/// A value a state is made of.
pub trait Persist: Sized {
    /// Appends the value.
    fn save(&self, w: &mut StateWriter<'_>);
    /// Reads it back.
    fn load(r: &mut StateReader<'_>) -> Result<Self, StateError>;
}

macro_rules! persist_le {
    ($($t:ty),*) => {$(
        impl Persist for $t {
            fn save(&self, w: &mut StateWriter<'_>) {
                w.bytes(&self.to_le_bytes());
            }
            fn load(r: &mut StateReader<'_>) -> Result<Self, StateError> {
                let b = r.take(size_of::<$t>())?;
                Ok(<$t>::from_le_bytes(b.try_into().expect("the length is the type's")))
            }
        }
    )*};
}

persist_le!(u8, u16, u32, u64, i64);

impl Persist for f64 {
    fn save(&self, w: &mut StateWriter<'_>) {
        w.bytes(&self.to_bits().to_le_bytes());
    }
    fn load(r: &mut StateReader<'_>) -> Result<Self, StateError> {
        Ok(f64::from_bits(u64::load(r)?))
    }
}

impl Persist for usize {
    fn save(&self, w: &mut StateWriter<'_>) {
        (*self as u64).save(w);
    }
    fn load(r: &mut StateReader<'_>) -> Result<Self, StateError> {
        Ok(u64::load(r)? as usize)
    }
}

impl Persist for bool {
    fn save(&self, w: &mut StateWriter<'_>) {
        w.bytes(&[*self as u8]);
    }
    fn load(r: &mut StateReader<'_>) -> Result<Self, StateError> {
        let at = r.pos;
        match r.take(1)?[0] {
            0 => Ok(false),
            1 => Ok(true),
            value => Err(StateError::BadFlag { at, value }),
        }
    }
}

impl<T: Persist> Persist for Option<T> {
    fn save(&self, w: &mut StateWriter<'_>) {
        self.is_some().save(w);
        if let Some(v) = self {
            v.save(w);
        }
    }
    fn load(r: &mut StateReader<'_>) -> Result<Self, StateError> {
        match bool::load(r)? {
            true => Ok(Some(T::load(r)?)),
            false => Ok(None),
        }
    }
}

impl<T: Persist + Copy + Default, const N: usize> Persist for [T; N] {
    fn save(&self, w: &mut StateWriter<'_>) {
        for v in self {
            v.save(w);
        }
    }
    fn load(r: &mut StateReader<'_>) -> Result<Self, StateError> {
        let mut a = [T::default(); N];
        for v in &mut a {
            *v = T::load(r)?;
        }
        Ok(a)
    }
}

impl Persist for () {
    fn save(&self, _: &mut StateWriter<'_>) {}
    fn load(_: &mut StateReader<'_>) -> Result<Self, StateError> {
        Ok(())
    }
}

impl<A: Persist> Persist for (A,) {
    fn save(&self, w: &mut StateWriter<'_>) {
        self.0.save(w);
    }
    fn load(r: &mut StateReader<'_>) -> Result<Self, StateError> {
        Ok((A::load(r)?,))
    }
}

impl<A: Persist, B: Persist> Persist for (A, B) {
    fn save(&self, w: &mut StateWriter<'_>) {
        self.0.save(w);
        self.1.save(w);
    }
    fn load(r: &mut StateReader<'_>) -> Result<Self, StateError> {
        Ok((A::load(r)?, B::load(r)?))
    }
}

impl<A: Persist, B: Persist, C: Persist> Persist for (A, B, C) {
    fn save(&self, w: &mut StateWriter<'_>) {
        self.0.save(w);
        self.1.save(w);
        self.2.save(w);
    }
    fn load(r: &mut StateReader<'_>) -> Result<Self, StateError> {
        Ok((A::load(r)?, B::load(r)?, C::load(r)?))
    }
}

/// Messages are saved as their bytes (every byte pattern is a value).
macro_rules! persist_message {
    ($($t:ty),* $(,)?) => {$(
        impl Persist for $t {
            fn save(&self, w: &mut StateWriter<'_>) {
                w.message(self);
            }
            fn load(r: &mut StateReader<'_>) -> Result<Self, StateError> {
                r.message()
            }
        }
    )*};
}

use flowbound_messages as m;
persist_message!(
    m::Header,
    m::SensorFrame,
    m::JointState,
    m::VelocityDemand,
    m::OperatorDemand,
    m::OperatorStick,
    m::PathProgress,
    m::VelocityCommand,
    m::FlowDiagnostics,
    m::SupplyLimit,
    m::ValveCommand,
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_read_back_bit_for_bit_and_errors_are_named() {
        let mut buf = [0u8; 64];
        let mut w = StateWriter::new(&mut buf);
        let nan = f64::from_bits(0x7ff8_dead_beef_0001);
        w.put(&nan);
        w.put(&Some(3u32));
        w.put(&None::<u64>);
        w.put(&[true, false]);
        w.put(&(-0.0f64, 7usize));
        let n = w.finish().unwrap();
        let mut r = StateReader::new(&buf[..n]);
        assert_eq!(r.get::<f64>().unwrap().to_bits(), nan.to_bits());
        assert_eq!(r.get::<Option<u32>>().unwrap(), Some(3));
        assert_eq!(r.get::<Option<u64>>().unwrap(), None);
        assert_eq!(r.get::<[bool; 2]>().unwrap(), [true, false]);
        let (z, k): (f64, usize) = r.get().unwrap();
        assert_eq!((z.to_bits(), k), ((-0.0f64).to_bits(), 7));
        r.finish().unwrap();
        // Cut, left over, too small, not a flag.
        let mut r = StateReader::new(&buf[..3]);
        assert!(matches!(r.get::<f64>(), Err(StateError::Short { .. })));
        assert_eq!(
            StateReader::new(&buf[..n]).finish(),
            Err(StateError::Trailing { left: n })
        );
        let mut small = [0u8; 4];
        let mut w = StateWriter::new(&mut small);
        w.put(&1.0f64);
        assert_eq!(w.finish(), Err(StateError::Overflow { capacity: 4 }));
        let mut r = StateReader::new(&[2u8]);
        assert_eq!(
            r.get::<bool>(),
            Err(StateError::BadFlag { at: 0, value: 2 })
        );
    }
}
