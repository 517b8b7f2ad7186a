//! MLX90640 32×24 thermal array as an IR source, driven through any
//! `embedded_hal::i2c::I2c` bus (with feature `i2c`: a Linux `/dev/i2c-N` through
//! linux-embedded-hal, see [`open_linux`]).
//!
//! Device protocol (Melexis datasheet, rev. 12): 16-bit big-endian registers at 16-bit
//! addresses; EEPROM `0x2400..0x2740` (832 words of calibration), RAM `0x0400..0x0740`
//! (768 pixel words + auxiliary words: Ta_VBE `0x0700`, gain `0x070A`, Ta_PTAT `0x0720`,
//! VddPix `0x072A`), status `0x8000` (bit 0 = subpage last measured, bit 3 = new data,
//! cleared by the reader), control 1 `0x800D` (bits 7–9 refresh rate, bit 12 chess
//! pattern). In chess mode each measurement updates one subpage: the pixels with
//! `(row + col) % 2 == subpage`.
//!
//! Conversion implemented (datasheet §11): supply voltage (kVdd, Vdd25), ambient
//! temperature from PTAT (KvPTAT, KtPTAT, Vptat25, alphaPTAT), gain, per-pixel offset
//! (average + row/column/remainder with scales), Kta and Kv (row/column parity tables with
//! scales), sensitivity alpha (reference + row/column/remainder with scales), emissivity and
//! the reflected temperature (Tr = Ta − 8 °C, the datasheet's open-air value) in the
//! Stefan–Boltzmann inversion `To = (V_IR/α + Tr⁴ − (Tr⁴ − Ta⁴)/ε)^¼`.
//! Simplified (documented): no compensation-pixel (CP) and TGC correction, no KsTa/KsTo
//! range corrections, no ADC-resolution correction of Vdd, no IL-chess correction, no
//! bad-pixel interpolation. These terms are each below ~1 °C for a device near 25 °C; a
//! field unit that needs better should add them here.
//!
//! [`standin::Mlx90640Standin`] is a faithful stand-in of the device on the bus: it
//! encodes calibration constants into a real EEPROM layout, alternates subpages, sets and
//! clears the status bits, and fills RAM from a known temperature field by inverting the
//! conversion above — so the tests check the bus protocol, the EEPROM bit-fields, subpage
//! merging and the conversion against a field known in °C.

use std::time::{Duration, Instant};

use embedded_hal::i2c::I2c;
use protocol::time::SharedClock;
use protocol::{CameraKind, SourceState};

use super::{FrameSource, SourceError, SourceStats, StatsTracker};
use crate::frame::{Frame, FrameData, ThermalImage};

/// Pixel columns.
pub const COLS: usize = 32;
/// Pixel rows.
pub const ROWS: usize = 24;
/// Pixels.
pub const PIXELS: usize = COLS * ROWS;
/// First EEPROM word.
pub const EEPROM_START: u16 = 0x2400;
/// EEPROM words.
pub const EEPROM_WORDS: usize = 832;
/// First RAM word.
pub const RAM_START: u16 = 0x0400;
/// RAM words (pixels and auxiliary data).
pub const RAM_WORDS: usize = 832;
/// Status register.
pub const REG_STATUS: u16 = 0x8000;
/// Control register 1.
pub const REG_CONTROL1: u16 = 0x800D;
/// Status bit: a new subpage is in RAM.
pub const STATUS_NEW_DATA: u16 = 0x0008;
/// Words per I2C read transaction.
const READ_CHUNK_WORDS: usize = 128;

fn signed(value: u16, bits: u32) -> i32 {
    let v = i32::from(value);
    let half = 1 << (bits - 1);
    if v >= half {
        v - (1 << bits)
    } else {
        v
    }
}

/// Calibration constants extracted from the EEPROM.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub k_vdd: f32,
    pub vdd25: f32,
    pub kv_ptat: f32,
    pub kt_ptat: f32,
    pub v_ptat25: f32,
    pub alpha_ptat: f32,
    pub gain_ee: f32,
    /// Per-pixel offset, counts.
    pub offset: Vec<f32>,
    /// Per-pixel sensitivity.
    pub alpha: Vec<f32>,
    /// Per-pixel offset drift with Ta, 1/°C.
    pub kta: Vec<f32>,
    /// Per-pixel offset drift with Vdd, 1/V.
    pub kv: Vec<f32>,
}

/// Index of the parity table entry used by Kta/Kv for pixel (row, col), both 0-based: the
/// datasheet counts from 1, so its "odd row" is an even 0-based row.
fn parity_index(row: usize, col: usize) -> usize {
    // 0: row odd (1-based), col odd; 1: row even, col odd; 2: row odd, col even; 3: even/even.
    match (row & 1 == 0, col & 1 == 0) {
        (true, true) => 0,
        (false, true) => 1,
        (true, false) => 2,
        (false, false) => 3,
    }
}

/// Four signed nibbles of `words`, low nibble first.
fn nibbles(words: &[u16]) -> Vec<i32> {
    words
        .iter()
        .flat_map(|w| (0..4).map(move |k| signed((w >> (4 * k)) & 0xF, 4)))
        .collect()
}

impl Calibration {
    /// Parses the 832 EEPROM words (datasheet §11.1).
    pub fn from_eeprom(ee: &[u16]) -> Result<Self, SourceError> {
        if ee.len() != EEPROM_WORDS {
            return Err(SourceError::Device {
                device: "mlx90640".into(),
                reason: format!("EEPROM has {} words, expected {EEPROM_WORDS}", ee.len()),
            });
        }
        let at = |addr: u16| ee[(addr - EEPROM_START) as usize];
        let k_vdd = (signed(at(0x2433) >> 8, 8) * 32) as f32;
        let vdd25 = (((i32::from(at(0x2433) & 0xFF)) - 256) * 32 - 8192) as f32;
        let kv_ptat = signed(at(0x2432) >> 10, 6) as f32 / 4096.0;
        let kt_ptat = signed(at(0x2432) & 0x03FF, 10) as f32 / 8.0;
        let v_ptat25 = signed(at(0x2431), 16) as f32;
        let alpha_ptat = f32::from((at(0x2410) & 0xF000) >> 12) / 4.0 + 8.0;
        let gain_ee = signed(at(0x2430), 16) as f32;

        // Offsets.
        let offset_avg = signed(at(0x2411), 16);
        let occ_rem_scale = at(0x2410) & 0x000F;
        let occ_col_scale = (at(0x2410) & 0x00F0) >> 4;
        let occ_row_scale = (at(0x2410) & 0x0F00) >> 8;
        let occ_row = nibbles(&ee[0x12..0x18]);
        let occ_col = nibbles(&ee[0x18..0x20]);
        // Sensitivities.
        let alpha_ref = f64::from(at(0x2421));
        let alpha_scale = ((at(0x2420) & 0xF000) >> 12) + 30;
        let acc_rem_scale = at(0x2420) & 0x000F;
        let acc_col_scale = (at(0x2420) & 0x00F0) >> 4;
        let acc_row_scale = (at(0x2420) & 0x0F00) >> 8;
        let acc_row = nibbles(&ee[0x22..0x28]);
        let acc_col = nibbles(&ee[0x28..0x30]);
        // Kta and Kv.
        let kta_rc = [
            signed(at(0x2436) >> 8, 8),
            signed(at(0x2437) >> 8, 8),
            signed(at(0x2436) & 0xFF, 8),
            signed(at(0x2437) & 0xFF, 8),
        ];
        let kta_scale1 = ((at(0x2438) & 0x00F0) >> 4) + 8;
        let kta_scale2 = at(0x2438) & 0x000F;
        let kv_rc = [
            signed((at(0x2434) >> 12) & 0xF, 4),
            signed((at(0x2434) >> 8) & 0xF, 4),
            signed((at(0x2434) >> 4) & 0xF, 4),
            signed(at(0x2434) & 0xF, 4),
        ];
        let kv_scale = (at(0x2438) & 0x0F00) >> 8;

        let mut cal = Calibration {
            k_vdd,
            vdd25,
            kv_ptat,
            kt_ptat,
            v_ptat25,
            alpha_ptat,
            gain_ee,
            offset: vec![0.0; PIXELS],
            alpha: vec![0.0; PIXELS],
            kta: vec![0.0; PIXELS],
            kv: vec![0.0; PIXELS],
        };
        for row in 0..ROWS {
            for col in 0..COLS {
                let p = row * COLS + col;
                let word = ee[0x40 + p];
                let offset = offset_avg
                    + (occ_row[row] << occ_row_scale)
                    + (occ_col[col] << occ_col_scale)
                    + (signed(word >> 10, 6) << occ_rem_scale);
                cal.offset[p] = offset as f32;
                let alpha = alpha_ref
                    + f64::from(acc_row[row] << acc_row_scale)
                    + f64::from(acc_col[col] << acc_col_scale)
                    + f64::from(signed((word & 0x03F0) >> 4, 6) << acc_rem_scale);
                cal.alpha[p] = (alpha / 2f64.powi(i32::from(alpha_scale))) as f32;
                let k = parity_index(row, col);
                let kta = kta_rc[k] + (signed((word & 0x000E) >> 1, 3) << kta_scale2);
                cal.kta[p] = kta as f32 / 2f32.powi(i32::from(kta_scale1));
                cal.kv[p] = kv_rc[k] as f32 / 2f32.powi(i32::from(kv_scale));
            }
        }
        Ok(cal)
    }

    /// Supply voltage from the VddPix RAM word, volts.
    pub fn vdd_v(&self, ram_vdd: u16) -> f32 {
        (signed(ram_vdd, 16) as f32 - self.vdd25) / self.k_vdd + 3.3
    }

    /// Ambient (die) temperature from the PTAT and VBE RAM words, °C.
    pub fn ta_c(&self, ram_ptat: u16, ram_vbe: u16, vdd_v: f32) -> f32 {
        let ptat = signed(ram_ptat, 16) as f32;
        let vbe = signed(ram_vbe, 16) as f32;
        let ptat_art = ptat / (ptat * self.alpha_ptat + vbe) * 262_144.0;
        (ptat_art / (1.0 + self.kv_ptat * (vdd_v - 3.3)) - self.v_ptat25) / self.kt_ptat + 25.0
    }
}

/// The frame state of one conversion: RAM words → object temperatures of one subpage.
pub fn object_temperatures(
    cal: &Calibration,
    ram: &[u16],
    subpage: u8,
    emissivity: f32,
    to_c: &mut [f32],
) -> f32 {
    let word = |addr: u16| ram[(addr - RAM_START) as usize];
    let vdd = cal.vdd_v(word(0x072A));
    let ta = cal.ta_c(word(0x0720), word(0x0700), vdd);
    let gain = cal.gain_ee / signed(word(0x070A), 16) as f32;
    let ta_k4 = (f64::from(ta) + 273.15).powi(4);
    let tr_k4 = (f64::from(ta) - 8.0 + 273.15).powi(4);
    let ta_tr = tr_k4 - (tr_k4 - ta_k4) / f64::from(emissivity);
    for row in 0..ROWS {
        for col in 0..COLS {
            if (row + col) % 2 != usize::from(subpage & 1) {
                continue;
            }
            let p = row * COLS + col;
            let raw = signed(ram[p], 16) as f32;
            let pix_os = raw * gain
                - cal.offset[p]
                    * (1.0 + cal.kta[p] * (ta - 25.0))
                    * (1.0 + cal.kv[p] * (vdd - 3.3));
            let v_ir = f64::from(pix_os / emissivity);
            let t4 = v_ir / f64::from(cal.alpha[p]) + ta_tr;
            to_c[p] = (t4.max(0.0).powf(0.25) - 273.15) as f32;
        }
    }
    ta
}

/// Refresh-rate code of control register 1 for a rate in Hz (nearest step).
pub fn refresh_code(refresh_hz: f32) -> u16 {
    let steps = [0.5f32, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0];
    steps
        .iter()
        .enumerate()
        .min_by(|a, b| {
            (a.1 - refresh_hz)
                .abs()
                .total_cmp(&(b.1 - refresh_hz).abs())
        })
        .map(|(i, _)| i as u16)
        .unwrap_or(3)
}

/// An MLX90640 on an I2C bus, as an IR frame source (°C frames of 32×24).
pub struct Mlx90640<I> {
    bus: I,
    address: u8,
    label: String,
    cal: Calibration,
    emissivity: f32,
    subpage_period: Duration,
    to_c: Vec<f32>,
    seen: [bool; 2],
    ram: Vec<u16>,
    clock: SharedClock,
    frame_index: u64,
    tracker: StatsTracker,
    last_ta_c: f32,
}

impl<I: I2c> Mlx90640<I> {
    /// Reads the EEPROM and sets refresh rate and chess mode.
    pub fn new(
        bus: I,
        address: u8,
        refresh_hz: f32,
        emissivity: f32,
        clock: SharedClock,
        label: impl Into<String>,
    ) -> Result<Self, SourceError> {
        let label = label.into();
        let mut dev = Self {
            bus,
            address,
            label,
            cal: Calibration::from_eeprom(&[0; EEPROM_WORDS])?,
            emissivity: emissivity.clamp(0.1, 1.0),
            subpage_period: Duration::from_secs_f32(1.0 / refresh_hz.clamp(0.5, 64.0)),
            to_c: vec![f32::NAN; PIXELS],
            seen: [false; 2],
            ram: vec![0; RAM_WORDS],
            clock,
            frame_index: 0,
            tracker: StatsTracker::default(),
            last_ta_c: f32::NAN,
        };
        let mut ee = vec![0u16; EEPROM_WORDS];
        dev.read_words(EEPROM_START, &mut ee)?;
        dev.cal = Calibration::from_eeprom(&ee)?;
        let control = dev.read_register(REG_CONTROL1)?;
        let control = (control & !0x0380) | (refresh_code(refresh_hz) << 7) | 0x1000;
        dev.write_register(REG_CONTROL1, control)?;
        Ok(dev)
    }

    fn bus_err(&self, what: &str, e: impl std::fmt::Debug) -> SourceError {
        SourceError::Device {
            device: self.label.clone(),
            reason: format!("{what}: {e:?}"),
        }
    }

    fn read_words(&mut self, start: u16, out: &mut [u16]) -> Result<(), SourceError> {
        let mut bytes = vec![0u8; READ_CHUNK_WORDS * 2];
        for (i, chunk) in out.chunks_mut(READ_CHUNK_WORDS).enumerate() {
            let addr = start + (i * READ_CHUNK_WORDS) as u16;
            let buf = &mut bytes[..chunk.len() * 2];
            let address = self.address;
            let result = self.bus.write_read(address, &addr.to_be_bytes(), buf);
            result.map_err(|e| self.bus_err(&format!("read {addr:#06x}"), e))?;
            for (w, b) in chunk.iter_mut().zip(buf.chunks_exact(2)) {
                *w = u16::from_be_bytes([b[0], b[1]]);
            }
        }
        Ok(())
    }

    fn read_register(&mut self, addr: u16) -> Result<u16, SourceError> {
        let mut w = [0u16];
        self.read_words(addr, &mut w)?;
        Ok(w[0])
    }

    fn write_register(&mut self, addr: u16, value: u16) -> Result<(), SourceError> {
        let [a0, a1] = addr.to_be_bytes();
        let [v0, v1] = value.to_be_bytes();
        let address = self.address;
        let result = self.bus.write(address, &[a0, a1, v0, v1]);
        result.map_err(|e| self.bus_err(&format!("write {addr:#06x}"), e))
    }

    /// Waits for a new subpage, reads it, converts its pixels; returns the subpage.
    pub fn read_subpage(&mut self) -> Result<u8, SourceError> {
        let deadline = Instant::now() + self.subpage_period * 3 + Duration::from_millis(100);
        let poll =
            (self.subpage_period / 10).clamp(Duration::from_millis(1), Duration::from_millis(20));
        let status = loop {
            let status = self.read_register(REG_STATUS)?;
            if status & STATUS_NEW_DATA != 0 {
                break status;
            }
            if Instant::now() > deadline {
                return Err(SourceError::Timeout {
                    device: self.label.clone(),
                    waited_ms: (self.subpage_period * 3).as_millis() as u64 + 100,
                });
            }
            std::thread::sleep(poll);
        };
        let mut ram = std::mem::take(&mut self.ram);
        let read = self.read_words(RAM_START, &mut ram);
        self.ram = ram;
        read?;
        self.write_register(REG_STATUS, status & !STATUS_NEW_DATA)?;
        let subpage = (status & 1) as u8;
        self.last_ta_c = object_temperatures(
            &self.cal,
            &self.ram,
            subpage,
            self.emissivity,
            &mut self.to_c,
        );
        self.seen[usize::from(subpage)] = true;
        Ok(subpage)
    }

    /// The calibration read from the EEPROM.
    pub fn calibration(&self) -> &Calibration {
        &self.cal
    }

    /// Die temperature of the last subpage, °C.
    pub fn ambient_c(&self) -> f32 {
        self.last_ta_c
    }
}

impl<I: I2c + Send> FrameSource for Mlx90640<I> {
    fn camera(&self) -> CameraKind {
        CameraKind::Ir
    }

    fn name(&self) -> String {
        self.label.clone()
    }

    /// A full 32×24 frame after every subpage once both subpages have been read.
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        loop {
            self.read_subpage()?;
            if self.seen == [true, true] {
                break;
            }
        }
        let frame = Frame::new(
            CameraKind::Ir,
            self.clock.now_us(),
            self.frame_index,
            FrameData::Thermal(ThermalImage {
                width: COLS as u32,
                height: ROWS as u32,
                celsius: self.to_c.clone(),
            }),
        );
        self.tracker.on_frame(self.frame_index);
        self.frame_index += 1;
        Ok(Some(frame))
    }

    fn stats(&self) -> SourceStats {
        let mut s = self.tracker.stats();
        if self.frame_index == 0 {
            s.state = SourceState::Running;
        }
        s
    }
}

/// Opens an MLX90640 on a Linux I2C bus (`/dev/i2c-1`).
#[cfg(feature = "i2c")]
pub fn open_linux(
    bus: &std::path::Path,
    address: u8,
    refresh_hz: f32,
    emissivity: f32,
    clock: SharedClock,
) -> Result<Mlx90640<linux_embedded_hal::I2cdev>, SourceError> {
    let dev = linux_embedded_hal::I2cdev::new(bus).map_err(|e| SourceError::Device {
        device: bus.display().to_string(),
        reason: e.to_string(),
    })?;
    Mlx90640::new(
        dev,
        address,
        refresh_hz,
        emissivity,
        clock,
        format!("mlx90640:{}@{address:#04x}", bus.display()),
    )
}

pub mod standin {
    //! A stand-in MLX90640 on an emulated I2C bus: EEPROM with encoded calibration,
    //! alternating chess subpages, status/control registers, RAM filled from a known
    //! temperature field (see the parent module docs).

    use super::*;
    use embedded_hal::i2c::{ErrorKind, ErrorType, NoAcknowledgeSource, Operation};

    /// The bus error of the stand-in.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum StandinError {
        /// No device answers at that address.
        NoDevice,
        /// A malformed transaction (odd length, unknown register).
        Protocol,
    }

    impl embedded_hal::i2c::Error for StandinError {
        fn kind(&self) -> ErrorKind {
            match self {
                StandinError::NoDevice => ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address),
                StandinError::Protocol => ErrorKind::Other,
            }
        }
    }

    /// Calibration constants the stand-in encodes into its EEPROM (raw field values).
    #[derive(Debug, Clone)]
    pub struct StandinConstants {
        pub k_vdd_raw: i8,
        pub vdd25_raw: u8,
        pub kv_ptat_raw: i8,
        pub kt_ptat_raw: i16,
        pub v_ptat25: i16,
        pub alpha_ptat_nibble: u8,
        pub gain_ee: i16,
        pub offset_avg: i16,
        pub alpha_ref: u16,
        pub alpha_scale_nibble: u8,
    }

    impl Default for StandinConstants {
        /// Values of the magnitude of a real device's.
        fn default() -> Self {
            Self {
                k_vdd_raw: -100,
                vdd25_raw: 0x5C,
                kv_ptat_raw: 22,
                kt_ptat_raw: 337,
                v_ptat25: 12273,
                alpha_ptat_nibble: 4,
                gain_ee: 6000,
                offset_avg: -60,
                alpha_ref: 0x2F00,
                alpha_scale_nibble: 6,
            }
        }
    }

    /// The emulated device.
    #[derive(Debug, Clone)]
    pub struct Mlx90640Standin {
        pub address: u8,
        eeprom: Vec<u16>,
        ram: Vec<u16>,
        status: u16,
        control1: u16,
        next_subpage: u8,
        /// Object temperature field the device looks at, °C (row-major 32×24).
        pub scene_c: Vec<f32>,
        /// Die temperature, °C.
        pub ambient_c: f32,
        /// Supply voltage, V.
        pub vdd_v: f32,
        pub emissivity: f32,
        /// Subpages measured.
        pub measurements: u64,
        /// When false the device stops measuring (a hung sensor).
        pub running: bool,
    }

    impl Mlx90640Standin {
        /// A device at `address` looking at `scene_c`.
        pub fn new(address: u8, constants: &StandinConstants, scene_c: Vec<f32>) -> Self {
            let mut ee = vec![0u16; EEPROM_WORDS];
            let c = constants;
            ee[0x33] = ((c.k_vdd_raw as u8 as u16) << 8) | u16::from(c.vdd25_raw);
            ee[0x32] =
                (((c.kv_ptat_raw as i32 as u16) & 0x3F) << 10) | ((c.kt_ptat_raw as u16) & 0x03FF);
            ee[0x31] = c.v_ptat25 as u16;
            // alphaPTAT nibble, occ row scale 1, occ col scale 0, occ rem scale 1.
            ee[0x10] = (u16::from(c.alpha_ptat_nibble) << 12) | (1 << 8) | 1;
            ee[0x11] = c.offset_avg as u16;
            ee[0x30] = c.gain_ee as u16;
            // Row / column offset and sensitivity corrections: small varied nibbles.
            for i in 0..6 {
                ee[0x12 + i] = pack_nibbles([(i as i32 % 5) - 2, 1, -1, (i as i32 % 3) - 1]);
                ee[0x22 + i] = pack_nibbles([(i as i32 % 3) - 1, 2, -2, 1]);
            }
            for i in 0..8 {
                ee[0x18 + i] = pack_nibbles([(i as i32 % 4) - 2, 0, 1, -1]);
                ee[0x28 + i] = pack_nibbles([1, (i as i32 % 3) - 1, 0, -1]);
            }
            ee[0x20] = (u16::from(c.alpha_scale_nibble) << 12) | (2 << 8) | (2 << 4) | 1;
            ee[0x21] = c.alpha_ref;
            // Kv parity table and Kta parity table, with their scales.
            ee[0x34] = pack_nibbles([3, 4, 5, 6]);
            ee[0x36] = ((90u8 as u16) << 8) | 70;
            ee[0x37] = ((80u8 as u16) << 8) | 60;
            ee[0x38] = (3 << 8) | (6 << 4) | 1;
            for p in 0..PIXELS {
                let off_rem = (p as i32 % 7) - 3;
                let alpha_rem = (p as i32 % 9) - 4;
                let kta_rem = (p as i32 % 5) - 2;
                ee[0x40 + p] = (((off_rem as u16) & 0x3F) << 10)
                    | (((alpha_rem as u16) & 0x3F) << 4)
                    | (((kta_rem as u16) & 0x7) << 1);
            }
            Self {
                address,
                eeprom: ee,
                ram: vec![0; RAM_WORDS],
                status: 0,
                control1: 0x1901,
                next_subpage: 0,
                scene_c,
                ambient_c: 31.0,
                vdd_v: 3.25,
                emissivity: 0.95,
                measurements: 0,
                running: true,
            }
        }

        /// The EEPROM contents.
        pub fn eeprom(&self) -> &[u16] {
            &self.eeprom
        }

        /// Chess-pattern bit of control register 1 (non-zero: chess mode).
        pub fn control1_chess(&self) -> u16 {
            self.control1 & 0x1000
        }

        /// Refresh-rate code last written to control register 1.
        pub fn refresh_code(&self) -> u16 {
            (self.control1 >> 7) & 0x7
        }

        /// Measures the next subpage into RAM (inverting the conversion) and sets the
        /// status bits.
        fn measure(&mut self) {
            let Ok(cal) = Calibration::from_eeprom(&self.eeprom) else {
                return;
            };
            let subpage = self.next_subpage;
            let at = |a: u16| (a - RAM_START) as usize;
            // Supply and die temperature words.
            let vdd_raw = cal.vdd25 + cal.k_vdd * (self.vdd_v - 3.3);
            self.ram[at(0x072A)] = (vdd_raw.round() as i32) as i16 as u16;
            let ptat = 1700.0f32;
            let ptat_art = ((self.ambient_c - 25.0) * cal.kt_ptat + cal.v_ptat25)
                * (1.0 + cal.kv_ptat * (self.vdd_v - 3.3));
            let vbe = ptat * 262_144.0 / ptat_art - ptat * cal.alpha_ptat;
            self.ram[at(0x0720)] = ptat as i16 as u16;
            self.ram[at(0x0700)] = (vbe.round() as i32) as i16 as u16;
            let gain_ram = 5900i16;
            self.ram[at(0x070A)] = gain_ram as u16;
            // Recompute the quantities the reader will see from the rounded words.
            let vdd = cal.vdd_v(self.ram[at(0x072A)]);
            let ta = cal.ta_c(self.ram[at(0x0720)], self.ram[at(0x0700)], vdd);
            let gain = cal.gain_ee / f32::from(gain_ram);
            let ta_k4 = (f64::from(ta) + 273.15).powi(4);
            let tr_k4 = (f64::from(ta) - 8.0 + 273.15).powi(4);
            let ta_tr = tr_k4 - (tr_k4 - ta_k4) / f64::from(self.emissivity);
            for row in 0..ROWS {
                for col in 0..COLS {
                    if (row + col) % 2 != usize::from(subpage) {
                        continue;
                    }
                    let p = row * COLS + col;
                    let t4 = (f64::from(self.scene_c[p]) + 273.15).powi(4);
                    let v_ir = f64::from(cal.alpha[p]) * (t4 - ta_tr);
                    let pix_os = v_ir * f64::from(self.emissivity);
                    let pix_gain = pix_os
                        + f64::from(cal.offset[p])
                            * f64::from(1.0 + cal.kta[p] * (ta - 25.0))
                            * f64::from(1.0 + cal.kv[p] * (vdd - 3.3));
                    let raw = (pix_gain / f64::from(gain))
                        .round()
                        .clamp(-32768.0, 32767.0);
                    self.ram[p] = raw as i16 as u16;
                }
            }
            self.status = (self.status & !0x0007) | u16::from(subpage) | STATUS_NEW_DATA;
            self.next_subpage ^= 1;
            self.measurements += 1;
        }

        fn read(&mut self, addr: u16, out: &mut [u8]) -> Result<(), StandinError> {
            if out.len() & 1 != 0 {
                return Err(StandinError::Protocol);
            }
            for (i, b) in out.chunks_exact_mut(2).enumerate() {
                let a = addr.wrapping_add(i as u16);
                let word = match a {
                    REG_STATUS => {
                        if self.running && self.status & STATUS_NEW_DATA == 0 {
                            self.measure();
                        }
                        self.status
                    }
                    REG_CONTROL1 => self.control1,
                    a if (EEPROM_START..EEPROM_START + EEPROM_WORDS as u16).contains(&a) => {
                        self.eeprom[(a - EEPROM_START) as usize]
                    }
                    a if (RAM_START..RAM_START + RAM_WORDS as u16).contains(&a) => {
                        self.ram[(a - RAM_START) as usize]
                    }
                    _ => return Err(StandinError::Protocol),
                };
                b.copy_from_slice(&word.to_be_bytes());
            }
            Ok(())
        }

        fn write(&mut self, bytes: &[u8]) -> Result<(), StandinError> {
            let [a0, a1, v0, v1] = bytes else {
                return Err(StandinError::Protocol);
            };
            let addr = u16::from_be_bytes([*a0, *a1]);
            let value = u16::from_be_bytes([*v0, *v1]);
            match addr {
                // The reader clears "new data"; the subpage bits are read-only.
                REG_STATUS => self.status = (self.status & 0x0007) | (value & !0x0007),
                REG_CONTROL1 => self.control1 = value,
                _ => return Err(StandinError::Protocol),
            }
            Ok(())
        }
    }

    fn pack_nibbles(values: [i32; 4]) -> u16 {
        values
            .iter()
            .enumerate()
            .fold(0u16, |acc, (k, v)| acc | (((*v as u16) & 0xF) << (4 * k)))
    }

    impl ErrorType for Mlx90640Standin {
        type Error = StandinError;
    }

    impl I2c for Mlx90640Standin {
        fn transaction(
            &mut self,
            address: u8,
            operations: &mut [Operation<'_>],
        ) -> Result<(), Self::Error> {
            if address != self.address {
                return Err(StandinError::NoDevice);
            }
            let mut pointer: Option<u16> = None;
            for op in operations.iter_mut() {
                match op {
                    Operation::Write(bytes) if bytes.len() == 2 => {
                        pointer = Some(u16::from_be_bytes([bytes[0], bytes[1]]));
                    }
                    Operation::Write(bytes) => self.write(bytes)?,
                    Operation::Read(buf) => {
                        let addr = pointer.ok_or(StandinError::Protocol)?;
                        self.read(addr, buf)?;
                        pointer = Some(addr.wrapping_add((buf.len() / 2) as u16));
                    }
                }
            }
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::standin::{Mlx90640Standin, StandinConstants};
    use super::*;
    use protocol::time::SystemClock;
    use std::sync::Arc;

    /// A warm background with a hot square (a motor at 80 °C) and a gradient.
    fn scene() -> Vec<f32> {
        (0..PIXELS)
            .map(|p| {
                let (row, col) = (p / COLS, p % COLS);
                if (8..12).contains(&row) && (20..25).contains(&col) {
                    80.0
                } else {
                    22.0 + col as f32 * 0.25 + row as f32 * 0.1
                }
            })
            .collect()
    }

    fn device(scene: Vec<f32>) -> Mlx90640<Mlx90640Standin> {
        let bus = Mlx90640Standin::new(0x33, &StandinConstants::default(), scene);
        Mlx90640::new(bus, 0x33, 8.0, 0.95, Arc::new(SystemClock), "mlx-standin").unwrap()
    }

    #[test]
    fn eeprom_fields_decode_to_the_encoded_constants() {
        let dev = device(scene());
        let cal = dev.calibration();
        assert_eq!(cal.k_vdd, -3200.0);
        assert_eq!(cal.vdd25, ((0x5C - 256) * 32 - 8192) as f32);
        assert_eq!(cal.kt_ptat, 337.0 / 8.0);
        assert_eq!(cal.kv_ptat, 22.0 / 4096.0);
        assert_eq!(cal.alpha_ptat, 9.0);
        assert_eq!(cal.gain_ee, 6000.0);
        // Per-pixel tables vary (row/col/remainder terms all contribute).
        let distinct = |v: &[f32]| {
            let mut s: Vec<i64> = v.iter().map(|x| (x * 1e12) as i64).collect();
            s.sort();
            s.dedup();
            s.len()
        };
        assert!(distinct(&cal.offset) > 10);
        assert!(distinct(&cal.alpha) > 10);
        assert!(distinct(&cal.kta) > 4);
        assert_eq!(distinct(&cal.kv), 4);
        assert!(
            cal.alpha.iter().all(|a| *a > 1e-8 && *a < 1e-6),
            "alpha of a real device's magnitude"
        );
    }

    #[test]
    fn frames_reproduce_the_scene_in_celsius() {
        let truth = scene();
        let mut dev = device(truth.clone());
        let frame = dev.next_frame().unwrap().unwrap();
        let FrameData::Thermal(t) = &frame.data else {
            panic!("not a thermal frame")
        };
        assert_eq!((t.width, t.height), (32, 24));
        let worst = t
            .celsius
            .iter()
            .zip(&truth)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 0.1, "worst pixel error {worst} °C");
        assert!(
            (dev.ambient_c() - 31.0).abs() < 0.05,
            "Ta {}",
            dev.ambient_c()
        );
        // Refresh rate 8 Hz → code 4 written to control 1, chess mode kept.
        assert_eq!(dev.bus.refresh_code(), 4);
        assert_ne!(dev.bus.control1_chess(), 0);
    }

    #[test]
    fn subpages_are_merged_and_the_scene_follows() {
        let mut dev = device(scene());
        dev.next_frame().unwrap();
        let measured = dev.bus.measurements;
        assert_eq!(measured, 2, "a first frame needs both subpages");
        // The motor cools down: one subpage later, half the pixels show it.
        for v in dev.bus.scene_c.iter_mut() {
            if *v == 80.0 {
                *v = 40.0;
            }
        }
        let frame = dev.next_frame().unwrap().unwrap();
        let FrameData::Thermal(t) = &frame.data else {
            panic!("not a thermal frame")
        };
        let hot: Vec<f32> = (0..PIXELS)
            .filter(|p| scene()[*p] == 80.0)
            .map(|p| t.celsius[p])
            .collect();
        let cooled = hot.iter().filter(|c| (**c - 40.0).abs() < 0.1).count();
        let still_hot = hot.iter().filter(|c| (**c - 80.0).abs() < 0.1).count();
        assert_eq!(cooled + still_hot, hot.len());
        assert!(
            cooled > 0 && still_hot > 0,
            "one chess subpage updated: {cooled} cooled, {still_hot} not yet"
        );
        let frame = dev.next_frame().unwrap().unwrap();
        let FrameData::Thermal(t) = &frame.data else {
            panic!("not a thermal frame")
        };
        assert!((0..PIXELS)
            .filter(|p| scene()[*p] == 80.0)
            .all(|p| (t.celsius[p] - 40.0).abs() < 0.1));
        assert_eq!(frame.frame_index, 2);
    }

    #[test]
    fn a_hung_sensor_times_out_and_a_wrong_address_fails() {
        let mut dev = device(scene());
        dev.next_frame().unwrap();
        dev.bus.running = false;
        let err = dev.next_frame().unwrap_err();
        assert!(matches!(err, SourceError::Timeout { .. }), "{err}");
        let bus = Mlx90640Standin::new(0x33, &StandinConstants::default(), scene());
        let err = Mlx90640::new(bus, 0x34, 4.0, 0.95, Arc::new(SystemClock), "wrong")
            .err()
            .unwrap();
        assert!(err.to_string().contains("wrong"), "{err}");
    }

    #[test]
    fn refresh_codes_follow_the_datasheet_steps() {
        assert_eq!(refresh_code(0.5), 0);
        assert_eq!(refresh_code(2.0), 2);
        assert_eq!(refresh_code(64.0), 7);
        assert_eq!(refresh_code(5.0), 3);
    }
}
