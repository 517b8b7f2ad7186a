//! MLX90640 32×24 thermal array as an IR source, driven through any
//! `embedded_hal::i2c::I2c` bus (with feature `i2c`: a Linux `/dev/i2c-N` through
//! linux-embedded-hal, see [`open_linux`]).
//!
//! Device protocol (Melexis datasheet, rev. 12): 16-bit big-endian registers at 16-bit
//! addresses; EEPROM `0x2400..0x2740` (832 words of calibration), RAM `0x0400..0x0740`
//! (768 pixel words + auxiliary words: Ta_VBE `0x0700`, CP subpage 0 `0x0708`, gain `0x070A`,
//! Ta_PTAT `0x0720`, CP subpage 1 `0x0728`, VddPix `0x072A`), status `0x8000` (bit 0 = subpage
//! last measured, bit 3 = new data), control 1 `0x800D` (bits 7–9 refresh rate, 10–11 ADC
//! resolution, bit 12 chess pattern). In chess mode each measurement updates one subpage: the
//! pixels with `(row + col) % 2 == subpage`.
//!
//! Reading a subpage: wait for "new data", clear it, *then* read the RAM, then read the status
//! again: if "new data" is set again a subpage landed during the read and the RAM mixes two
//! measurements, so it is discarded and read again.
//!
//! Conversion (datasheet §11, the order of Melexis' driver): Vdd with the ADC-resolution
//! correction; Ta from PTAT; gain; per-pixel offset with Kta and Kv (row/column parity tables in
//! the datasheet's order); interleaved/chess (IL) correction when the device reads in another
//! pattern than it was calibrated in; the compensation pixel (CP) of the pixel's pattern and
//! the TGC correction; emissivity; sensitivity α with the TGC term of that CP and KsTa; To with KsTo in the basic range, then
//! the extended ranges (corner temperatures CT3/CT4 and their KsTo). The reflected temperature
//! is the datasheet's open-air value Tr = Ta − 8 °C. Broken (EEPROM word 0) and outlier (bit 0)
//! pixels are replaced by the mean of their good 4-neighbours; more than 4 is an EEPROM error.
//!
//! Tested against the datasheet's worked example (its EEPROM and RAM words, its intermediate
//! and final values, pixel (12, 16)); [`standin::Mlx90640Standin`] replays given EEPROM and RAM
//! words on an emulated bus (it does not compute anything), for the bus protocol tests.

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
/// Control register 1: chess reading pattern.
pub const CONTROL1_CHESS: u16 = 0x1000;
/// Words per I2C read transaction.
const READ_CHUNK_WORDS: usize = 128;
/// At most this many bad (broken or outlier) pixels (datasheet: "maximum 4").
pub const MAX_BAD_PIXELS: usize = 4;
/// Reads of a subpage discarded in a row (a new subpage landed mid-read) before giving up.
const MAX_MIXED_READS: u32 = 4;

fn signed(value: u16, bits: u32) -> i32 {
    let v = i32::from(value);
    let half = 1 << (bits - 1);
    if v >= half {
        v - (1 << bits)
    } else {
        v
    }
}

/// Signed nibble `k` (0 = bits 0–3) of `word`.
fn nibble(word: u16, k: u32) -> i32 {
    signed((word >> (4 * k)) & 0xF, 4)
}

/// Unsigned nibble `k` of `word`.
fn unibble(word: u16, k: u32) -> u32 {
    u32::from((word >> (4 * k)) & 0xF)
}

fn hi_i8(word: u16) -> f64 {
    f64::from(signed(word >> 8, 8))
}

fn lo_i8(word: u16) -> f64 {
    f64::from(signed(word & 0xFF, 8))
}

/// Calibration constants extracted from the EEPROM (datasheet §11.1).
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub k_vdd: f64,
    pub vdd25: f64,
    pub kv_ptat: f64,
    pub kt_ptat: f64,
    pub v_ptat25: f64,
    pub alpha_ptat: f64,
    pub gain_ee: f64,
    /// ADC resolution the device was calibrated at (0–3: 16–19 bit).
    pub resolution_ee: u32,
    /// Sensitivity drift with Ta, 1/°C.
    pub ks_ta: f64,
    /// Sensitivity slope per object-temperature range, 1/°C (ranges from −40, 0, CT3, CT4).
    pub ks_to: [f64; 4],
    /// Corner temperatures CT1..CT4, °C (−40, 0, CT3, CT4).
    pub ct: [f64; 4],
    /// Thermal gradient coefficient.
    pub tgc: f64,
    /// Compensation-pixel sensitivity per subpage.
    pub cp_alpha: [f64; 2],
    /// Compensation-pixel offset per subpage, counts.
    pub cp_offset: [f64; 2],
    pub cp_kta: f64,
    pub cp_kv: f64,
    /// Interleaved/chess corrections (datasheet's ilChessC1..3).
    pub il_chess: [f64; 3],
    /// Whether the device was calibrated in chess mode.
    pub calibrated_chess: bool,
    /// Per-pixel offset, counts.
    pub offset: Vec<f64>,
    /// Per-pixel sensitivity before the TGC term.
    pub alpha: Vec<f64>,
    /// Per-pixel offset drift with Ta, 1/°C.
    pub kta: Vec<f64>,
    /// Per-pixel offset drift with Vdd, 1/V.
    pub kv: Vec<f64>,
    /// Broken (EEPROM word 0) and outlier (bit 0) pixels, row-major indices.
    pub bad_pixels: Vec<usize>,
}

/// Index of a pixel's entry in the Kta/Kv parity tables, 0-based row and column: the
/// datasheet's (1-based) odd row / odd column is entry 0, odd row / even column 1, even row /
/// odd column 2, even row / even column 3.
pub fn parity_index(row: usize, col: usize) -> usize {
    2 * (row & 1) + (col & 1)
}

impl Calibration {
    /// All-zero constants, held only until the EEPROM has been read.
    fn placeholder() -> Self {
        Self {
            k_vdd: 0.0,
            vdd25: 0.0,
            kv_ptat: 0.0,
            kt_ptat: 0.0,
            v_ptat25: 0.0,
            alpha_ptat: 0.0,
            gain_ee: 0.0,
            resolution_ee: 0,
            ks_ta: 0.0,
            ks_to: [0.0; 4],
            ct: [0.0; 4],
            tgc: 0.0,
            cp_alpha: [0.0; 2],
            cp_offset: [0.0; 2],
            cp_kta: 0.0,
            cp_kv: 0.0,
            il_chess: [0.0; 3],
            calibrated_chess: true,
            offset: Vec::new(),
            alpha: Vec::new(),
            kta: Vec::new(),
            kv: Vec::new(),
            bad_pixels: Vec::new(),
        }
    }

    /// Parses the 832 EEPROM words (datasheet §11.1).
    pub fn from_eeprom(ee: &[u16]) -> Result<Self, SourceError> {
        let err = |reason: String| SourceError::Device {
            device: "mlx90640".into(),
            reason,
        };
        if ee.len() != EEPROM_WORDS {
            return Err(err(format!(
                "EEPROM has {} words, expected {EEPROM_WORDS}",
                ee.len()
            )));
        }
        let at = |addr: u16| ee[(addr - EEPROM_START) as usize];
        let k_vdd = f64::from(signed(at(0x2433) >> 8, 8) * 32);
        let vdd25 = f64::from((i32::from(at(0x2433) & 0xFF) - 256) * 32 - 8192);
        let kv_ptat = f64::from(signed(at(0x2432) >> 10, 6)) / 4096.0;
        let kt_ptat = f64::from(signed(at(0x2432) & 0x03FF, 10)) / 8.0;
        let v_ptat25 = f64::from(signed(at(0x2431), 16));
        let alpha_ptat = f64::from(unibble(at(0x2410), 3)) / 4.0 + 8.0;
        let gain_ee = f64::from(signed(at(0x2430), 16));
        let resolution_ee = u32::from((at(0x2438) & 0x3000) >> 12);
        let ks_ta = hi_i8(at(0x243C)) / 8192.0;
        let tgc = lo_i8(at(0x243C)) / 32.0;
        // KsTo and corner temperatures.
        let step = f64::from((at(0x243F) & 0x3000) >> 12) * 10.0;
        let ct3 = f64::from(unibble(at(0x243F), 1)) * step;
        let ct4 = ct3 + f64::from(unibble(at(0x243F), 2)) * step;
        let ks_to_scale = 2f64.powi(unibble(at(0x243F), 0) as i32 + 8);
        let ks_to = [
            lo_i8(at(0x243D)) / ks_to_scale,
            hi_i8(at(0x243D)) / ks_to_scale,
            lo_i8(at(0x243E)) / ks_to_scale,
            hi_i8(at(0x243E)) / ks_to_scale,
        ];
        // Kta / Kv scales.
        let kta_scale1 = 2f64.powi(unibble(at(0x2438), 1) as i32 + 8);
        let kta_scale2 = unibble(at(0x2438), 0);
        let kv_scale = 2f64.powi(unibble(at(0x2438), 2) as i32);
        // Compensation pixel.
        let alpha_scale_cp = 2f64.powi(unibble(at(0x2420), 3) as i32 + 27);
        let cp_alpha0 = f64::from(signed(at(0x2439) & 0x03FF, 10)) / alpha_scale_cp;
        let cp_alpha1 = (1.0 + f64::from(signed(at(0x2439) >> 10, 6)) / 128.0) * cp_alpha0;
        let cp_offset0 = f64::from(signed(at(0x243A) & 0x03FF, 10));
        let cp_offset1 = cp_offset0 + f64::from(signed(at(0x243A) >> 10, 6));
        let cp_kta = lo_i8(at(0x243B)) / kta_scale1;
        let cp_kv = hi_i8(at(0x243B)) / kv_scale;
        // Interleaved/chess corrections and the calibration pattern.
        let il_chess = [
            f64::from(signed(at(0x2435) & 0x003F, 6)) / 16.0,
            f64::from(signed((at(0x2435) & 0x07C0) >> 6, 5)) / 2.0,
            f64::from(signed((at(0x2435) & 0xF800) >> 11, 5)) / 8.0,
        ];
        let calibrated_chess = at(0x240A) & 0x0800 == 0;

        // Offsets.
        let offset_avg = signed(at(0x2411), 16);
        let occ_rem_scale = unibble(at(0x2410), 0);
        let occ_col_scale = unibble(at(0x2410), 1);
        let occ_row_scale = unibble(at(0x2410), 2);
        // Sensitivities.
        let alpha_ref = f64::from(at(0x2421));
        let alpha_scale = 2f64.powi(unibble(at(0x2420), 3) as i32 + 30);
        let acc_rem_scale = unibble(at(0x2420), 0);
        let acc_col_scale = unibble(at(0x2420), 1);
        let acc_row_scale = unibble(at(0x2420), 2);
        // Kta / Kv parity tables, in parity_index order.
        let kta_rc = [
            hi_i8(at(0x2436)), // row odd, column odd (1-based)
            hi_i8(at(0x2437)), // row odd, column even
            lo_i8(at(0x2436)), // row even, column odd
            lo_i8(at(0x2437)), // row even, column even
        ];
        let kv_rc = [
            nibble(at(0x2434), 3),
            nibble(at(0x2434), 1),
            nibble(at(0x2434), 2),
            nibble(at(0x2434), 0),
        ];

        let mut cal = Calibration {
            k_vdd,
            vdd25,
            kv_ptat,
            kt_ptat,
            v_ptat25,
            alpha_ptat,
            gain_ee,
            resolution_ee,
            ks_ta,
            ks_to,
            ct: [-40.0, 0.0, ct3, ct4],
            tgc,
            cp_alpha: [cp_alpha0, cp_alpha1],
            cp_offset: [cp_offset0, cp_offset1],
            cp_kta,
            cp_kv,
            il_chess,
            calibrated_chess,
            offset: vec![0.0; PIXELS],
            alpha: vec![0.0; PIXELS],
            kta: vec![0.0; PIXELS],
            kv: vec![0.0; PIXELS],
            bad_pixels: Vec::new(),
        };
        for row in 0..ROWS {
            let occ_row = nibble(ee[0x12 + row / 4], (row % 4) as u32);
            let acc_row = nibble(ee[0x22 + row / 4], (row % 4) as u32);
            for col in 0..COLS {
                let occ_col = nibble(ee[0x18 + col / 4], (col % 4) as u32);
                let acc_col = nibble(ee[0x28 + col / 4], (col % 4) as u32);
                let p = row * COLS + col;
                let word = ee[0x40 + p];
                if word == 0 || word & 1 == 1 {
                    cal.bad_pixels.push(p);
                }
                cal.offset[p] = f64::from(
                    offset_avg
                        + (occ_row << occ_row_scale)
                        + (occ_col << occ_col_scale)
                        + (signed(word >> 10, 6) << occ_rem_scale),
                );
                let alpha = alpha_ref
                    + f64::from(acc_row << acc_row_scale)
                    + f64::from(acc_col << acc_col_scale)
                    + f64::from(signed((word & 0x03F0) >> 4, 6) << acc_rem_scale);
                cal.alpha[p] = alpha / alpha_scale;
                let k = parity_index(row, col);
                let kta = kta_rc[k] + f64::from(signed((word & 0x000E) >> 1, 3) << kta_scale2);
                cal.kta[p] = kta / kta_scale1;
                cal.kv[p] = f64::from(kv_rc[k]) / kv_scale;
            }
        }
        if cal.bad_pixels.len() > MAX_BAD_PIXELS {
            return Err(err(format!(
                "{} broken or outlier pixels in the EEPROM (at most {MAX_BAD_PIXELS})",
                cal.bad_pixels.len()
            )));
        }
        Ok(cal)
    }

    /// Supply voltage from the VddPix RAM word, volts, corrected for an ADC resolution
    /// (`resolution_ram`, control 1 bits 10–11) other than the calibration's.
    pub fn vdd_v(&self, ram_vdd: u16, resolution_ram: u32) -> f64 {
        let correction = 2f64.powi(self.resolution_ee as i32) / 2f64.powi(resolution_ram as i32);
        (correction * f64::from(signed(ram_vdd, 16)) - self.vdd25) / self.k_vdd + 3.3
    }

    /// VPTAT_art from the PTAT and VBE RAM words.
    pub fn v_ptat_art(&self, ram_ptat: u16, ram_vbe: u16) -> f64 {
        let ptat = f64::from(signed(ram_ptat, 16));
        let vbe = f64::from(signed(ram_vbe, 16));
        ptat / (ptat * self.alpha_ptat + vbe) * 262_144.0
    }

    /// Ambient (die) temperature from the PTAT and VBE RAM words, °C.
    pub fn ta_c(&self, ram_ptat: u16, ram_vbe: u16, vdd_v: f64) -> f64 {
        let art = self.v_ptat_art(ram_ptat, ram_vbe);
        (art / (1.0 + self.kv_ptat * (vdd_v - 3.3)) - self.v_ptat25) / self.kt_ptat + 25.0
    }

    /// Pixel `p`'s sensitivity with the TGC term of the compensation pixel of its reading
    /// pattern (`pattern`: its subpage) and KsTa (datasheet §11.2.2.8, α_comp).
    pub fn alpha_compensated(&self, p: usize, pattern: usize, ta_c: f64) -> f64 {
        let cp_alpha = self.cp_alpha[pattern & 1];
        (self.alpha[p] - self.tgc * cp_alpha) * (1.0 + self.ks_ta * (ta_c - 25.0))
    }

    /// To (°C) in the basic range (0 °C..CT3, KsTo2) from the compensated IR signal.
    pub fn to_basic_c(&self, v_ir: f64, alpha_comp: f64, ta_r: f64) -> f64 {
        let ks = self.ks_to[1];
        let sx = ks
            * (alpha_comp.powi(3) * v_ir + alpha_comp.powi(4) * ta_r)
                .sqrt()
                .sqrt();
        (v_ir / (alpha_comp * (1.0 - ks * 273.15) + sx) + ta_r)
            .sqrt()
            .sqrt()
            - 273.15
    }

    /// To (°C) in the range the basic estimate `to_basic` falls in (datasheet §11.2.2.9.1).
    pub fn to_extended_c(&self, to_basic: f64, v_ir: f64, alpha_comp: f64, ta_r: f64) -> f64 {
        let range = if to_basic < self.ct[1] {
            0
        } else if to_basic < self.ct[2] {
            1
        } else if to_basic < self.ct[3] {
            2
        } else {
            3
        };
        let corr = [
            1.0 / (1.0 + self.ks_to[0] * 40.0),
            1.0,
            1.0 + self.ks_to[1] * self.ct[2],
            (1.0 + self.ks_to[1] * self.ct[2]) * (1.0 + self.ks_to[2] * (self.ct[3] - self.ct[2])),
        ][range];
        (v_ir / (alpha_comp * corr * (1.0 + self.ks_to[range] * (to_basic - self.ct[range])))
            + ta_r)
            .sqrt()
            .sqrt()
            - 273.15
    }
}

/// The per-frame terms of one subpage's RAM (datasheet §11.2.2.1–11.2.2.6).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameTerms {
    /// Supply voltage, V.
    pub vdd_v: f64,
    /// Ambient (die) temperature, °C.
    pub ta_c: f64,
    /// Gain compensation factor.
    pub gain: f64,
    /// Compensation-pixel signal per subpage after gain, offset, Ta and Vdd.
    pub cp: [f64; 2],
    /// Whether the pixels need the interleaved/chess (IL) correction.
    pub il_correction: bool,
}

impl FrameTerms {
    /// The terms of `ram` read with control register 1 = `control1`.
    pub fn new(cal: &Calibration, ram: &[u16], control1: u16) -> Self {
        let word = |addr: u16| ram[(addr - RAM_START) as usize];
        let resolution_ram = u32::from((control1 >> 10) & 0x3);
        let vdd_v = cal.vdd_v(word(0x072A), resolution_ram);
        let ta_c = cal.ta_c(word(0x0720), word(0x0700), vdd_v);
        let gain = cal.gain_ee / f64::from(signed(word(0x070A), 16));
        let chess = control1 & CONTROL1_CHESS != 0;
        let il_correction = chess != cal.calibrated_chess;
        let drift = (1.0 + cal.cp_kta * (ta_c - 25.0)) * (1.0 + cal.cp_kv * (vdd_v - 3.3));
        let cp0 = f64::from(signed(word(0x0708), 16)) * gain - cal.cp_offset[0] * drift;
        let il_cp = if il_correction { cal.il_chess[0] } else { 0.0 };
        let cp1 = f64::from(signed(word(0x0728), 16)) * gain - (cal.cp_offset[1] + il_cp) * drift;
        Self {
            vdd_v,
            ta_c,
            gain,
            cp: [cp0, cp1],
            il_correction,
        }
    }

    /// Pixel `p`'s IR signal after gain, offset (Kta, Kv) and the IL correction.
    pub fn pixel_offset_compensated(&self, cal: &Calibration, p: usize, raw: u16) -> f64 {
        let mut v = f64::from(signed(raw, 16)) * self.gain
            - cal.offset[p]
                * (1.0 + cal.kta[p] * (self.ta_c - 25.0))
                * (1.0 + cal.kv[p] * (self.vdd_v - 3.3));
        if self.il_correction {
            let il_pattern = ((p / COLS) % 2) as f64;
            // The datasheet's ConversionPattern: ((p+2)/4 − (p+3)/4 + (p+1)/4 − p/4) of integer
            // divisions, which is +1, 0 or −1 by p mod 4.
            let conversion = (((p + 2) / 4) as f64 - p.div_ceil(4) as f64 + ((p + 1) / 4) as f64
                - (p / 4) as f64)
                * (1.0 - 2.0 * il_pattern);
            v += cal.il_chess[2] * (2.0 * il_pattern - 1.0) - cal.il_chess[1] * conversion;
        }
        v
    }
}

/// Converts one subpage of `ram` (read with control 1 = `control1`) into `to_c`: the pixels of
/// `subpage` get their object temperature in °C; returns the frame terms (Ta among them).
pub fn object_temperatures(
    cal: &Calibration,
    ram: &[u16],
    control1: u16,
    subpage: u8,
    emissivity: f64,
    to_c: &mut [f32],
) -> FrameTerms {
    let terms = FrameTerms::new(cal, ram, control1);
    let chess = control1 & CONTROL1_CHESS != 0;
    let sp = usize::from(subpage & 1);
    let ta_k4 = (terms.ta_c + 273.15).powi(4);
    let tr_k4 = (terms.ta_c - 8.0 + 273.15).powi(4);
    let ta_r = tr_k4 - (tr_k4 - ta_k4) / emissivity;
    for p in 0..PIXELS {
        let (row, col) = (p / COLS, p % COLS);
        let pattern = if chess { (row + col) % 2 } else { row % 2 };
        if pattern != sp {
            continue;
        }
        let v = terms.pixel_offset_compensated(cal, p, ram[p]);
        let v_ir = (v - cal.tgc * terms.cp[sp]) / emissivity;
        let alpha = cal.alpha_compensated(p, sp, terms.ta_c);
        let basic = cal.to_basic_c(v_ir, alpha, ta_r);
        to_c[p] = cal.to_extended_c(basic, v_ir, alpha, ta_r) as f32;
    }
    terms
}

/// Replaces each bad pixel's value by the mean of its good (and finite) 4-neighbours.
pub fn fill_bad_pixels(to_c: &mut [f32], bad: &[usize]) {
    for &p in bad {
        let (row, col) = (p / COLS, p % COLS);
        let mut neighbours = Vec::with_capacity(4);
        if col > 0 {
            neighbours.push(p - 1);
        }
        if col + 1 < COLS {
            neighbours.push(p + 1);
        }
        if row > 0 {
            neighbours.push(p - COLS);
        }
        if row + 1 < ROWS {
            neighbours.push(p + COLS);
        }
        let good: Vec<f32> = neighbours
            .into_iter()
            .filter(|q| !bad.contains(q))
            .map(|q| to_c[q])
            .filter(|v| v.is_finite())
            .collect();
        if !good.is_empty() {
            to_c[p] = good.iter().sum::<f32>() / good.len() as f32;
        }
    }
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
    emissivity: f64,
    control1: u16,
    subpage_period: Duration,
    to_c: Vec<f32>,
    seen: [bool; 2],
    ram: Vec<u16>,
    clock: SharedClock,
    frame_index: u64,
    tracker: StatsTracker,
    last_ta_c: f32,
    mixed_reads: u64,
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
        let mut ee = vec![0u16; EEPROM_WORDS];
        let mut dev = Self {
            bus,
            address,
            label,
            cal: Calibration::placeholder(),
            emissivity: f64::from(emissivity.clamp(0.1, 1.0)),
            control1: 0,
            subpage_period: Duration::from_secs_f32(1.0 / refresh_hz.clamp(0.5, 64.0)),
            to_c: vec![f32::NAN; PIXELS],
            seen: [false; 2],
            ram: vec![0; RAM_WORDS],
            clock,
            frame_index: 0,
            tracker: StatsTracker::default(),
            last_ta_c: f32::NAN,
            mixed_reads: 0,
        };
        dev.read_words(EEPROM_START, &mut ee)?;
        dev.cal = Calibration::from_eeprom(&ee).map_err(|e| match e {
            SourceError::Device { reason, .. } => SourceError::Device {
                device: dev.label.clone(),
                reason,
            },
            other => other,
        })?;
        let control = dev.read_register(REG_CONTROL1)?;
        let control = (control & !0x0380) | (refresh_code(refresh_hz) << 7) | CONTROL1_CHESS;
        dev.write_register(REG_CONTROL1, control)?;
        dev.control1 = control;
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

    /// Waits for "new data" and returns the status word.
    fn wait_new_data(&mut self) -> Result<u16, SourceError> {
        let deadline = Instant::now() + self.subpage_period * 3 + Duration::from_millis(100);
        let poll =
            (self.subpage_period / 10).clamp(Duration::from_millis(1), Duration::from_millis(20));
        loop {
            let status = self.read_register(REG_STATUS)?;
            if status & STATUS_NEW_DATA != 0 {
                return Ok(status);
            }
            if Instant::now() > deadline {
                return Err(SourceError::Timeout {
                    device: self.label.clone(),
                    waited_ms: (self.subpage_period * 3).as_millis() as u64 + 100,
                });
            }
            std::thread::sleep(poll);
        }
    }

    /// Waits for a new subpage, reads it (again if another subpage landed during the read),
    /// converts its pixels; returns the subpage.
    pub fn read_subpage(&mut self) -> Result<u8, SourceError> {
        for _ in 0..MAX_MIXED_READS {
            let status = self.wait_new_data()?;
            // Clear "new data" first: if it is set again after the read, the RAM changed under it.
            self.write_register(REG_STATUS, status & !STATUS_NEW_DATA)?;
            let mut ram = std::mem::take(&mut self.ram);
            let read = self.read_words(RAM_START, &mut ram);
            self.ram = ram;
            read?;
            let after = self.read_register(REG_STATUS)?;
            if after & STATUS_NEW_DATA != 0 {
                self.mixed_reads += 1;
                continue;
            }
            let subpage = (status & 1) as u8;
            let terms = object_temperatures(
                &self.cal,
                &self.ram,
                self.control1,
                subpage,
                self.emissivity,
                &mut self.to_c,
            );
            self.last_ta_c = terms.ta_c as f32;
            self.seen[usize::from(subpage)] = true;
            return Ok(subpage);
        }
        Err(SourceError::Device {
            device: self.label.clone(),
            reason: format!(
                "{MAX_MIXED_READS} RAM reads in a row overlapped a new subpage (bus too slow \
                 for the refresh rate?)"
            ),
        })
    }

    /// The calibration read from the EEPROM.
    pub fn calibration(&self) -> &Calibration {
        &self.cal
    }

    /// Die temperature of the last subpage, °C.
    pub fn ambient_c(&self) -> f32 {
        self.last_ta_c
    }

    /// RAM reads discarded because a new subpage landed during them.
    pub fn mixed_reads(&self) -> u64 {
        self.mixed_reads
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
        let mut celsius = self.to_c.clone();
        fill_bad_pixels(&mut celsius, &self.cal.bad_pixels);
        let frame = Frame::new(
            CameraKind::Ir,
            self.clock.now_us(),
            self.frame_index,
            FrameData::Thermal(ThermalImage {
                width: COLS as u32,
                height: ROWS as u32,
                celsius,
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
    //! A stand-in MLX90640 on an emulated I2C bus that *replays* given words: its EEPROM, and
    //! the RAM of each subpage, alternately, with the status and control registers kept as the
    //! device keeps them. It computes nothing (the conversion is tested against the datasheet's
    //! worked example, not against an inverse of itself); it tests the bus protocol, subpage
    //! merging and the read that a new subpage overlaps.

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

    /// The emulated device.
    #[derive(Debug, Clone)]
    pub struct Mlx90640Standin {
        pub address: u8,
        eeprom: Vec<u16>,
        /// The RAM a measurement of subpage 0 and of subpage 1 writes (832 words each).
        pub subpage_ram: [Vec<u16>; 2],
        ram: Vec<u16>,
        status: u16,
        control1: u16,
        next_subpage: u8,
        /// Subpages measured.
        pub measurements: u64,
        /// When false the device stops measuring (a hung sensor).
        pub running: bool,
        /// Measure the next subpage in the middle of the next RAM read (once).
        pub land_during_next_read: bool,
        /// Status reads in a row that found no new data (a measurement takes one poll).
        idle_polls: u32,
    }

    impl Mlx90640Standin {
        /// A device at `address` with `eeprom` (832 words) measuring `subpage_ram`.
        pub fn new(address: u8, eeprom: Vec<u16>, subpage_ram: [Vec<u16>; 2]) -> Self {
            Self {
                address,
                eeprom,
                subpage_ram,
                ram: vec![0; RAM_WORDS],
                status: 0,
                control1: 0x0901,
                next_subpage: 0,
                measurements: 0,
                running: true,
                land_during_next_read: false,
                idle_polls: 0,
            }
        }

        /// Chess-pattern bit of control register 1 (non-zero: chess mode).
        pub fn control1_chess(&self) -> u16 {
            self.control1 & CONTROL1_CHESS
        }

        /// Refresh-rate code last written to control register 1.
        pub fn refresh_code(&self) -> u16 {
            (self.control1 >> 7) & 0x7
        }

        /// Control register 1 as last written.
        pub fn control1(&self) -> u16 {
            self.control1
        }

        /// Writes the next subpage's RAM and sets the status bits.
        fn measure(&mut self) {
            let sp = self.next_subpage;
            let src = &self.subpage_ram[usize::from(sp)];
            let n = src.len().min(RAM_WORDS);
            self.ram[..n].copy_from_slice(&src[..n]);
            self.status = (self.status & !0x0007) | u16::from(sp) | STATUS_NEW_DATA;
            self.next_subpage ^= 1;
            self.measurements += 1;
        }

        fn read(&mut self, addr: u16, out: &mut [u8]) -> Result<(), StandinError> {
            if out.len() & 1 != 0 {
                return Err(StandinError::Protocol);
            }
            let ram_range = RAM_START..RAM_START + RAM_WORDS as u16;
            // A later chunk of a RAM read: the next subpage lands now if asked to.
            if self.land_during_next_read && ram_range.contains(&addr) && addr > RAM_START {
                self.land_during_next_read = false;
                self.measure();
            }
            for (i, b) in out.chunks_exact_mut(2).enumerate() {
                let a = addr.wrapping_add(i as u16);
                let word = match a {
                    REG_STATUS => {
                        // The status read right after a RAM read finds no new data; the
                        // poll after it finds the next measurement.
                        if self.status & STATUS_NEW_DATA != 0 {
                            self.idle_polls = 0;
                        } else if self.running && self.idle_polls >= 1 {
                            self.idle_polls = 0;
                            self.measure();
                        } else {
                            self.idle_polls += 1;
                        }
                        self.status
                    }
                    REG_CONTROL1 => self.control1,
                    a if (EEPROM_START..EEPROM_START + EEPROM_WORDS as u16).contains(&a) => {
                        self.eeprom[(a - EEPROM_START) as usize]
                    }
                    a if ram_range.contains(&a) => self.ram[(a - RAM_START) as usize],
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
    //! The datasheet's worked example (MLX90640 datasheet rev. 12, §11.2: EEPROM words
    //! 0x2410–0x243F, pixel (12, 16) = 0x08A0, and RAM words 0x056F, 0x0700, 0x0708, 0x070A,
    //! 0x0720, 0x0728, 0x072A), as transcribed in the mlx9064x crate's tests and the ceri
    //! Java port's `RamDataBehavior`; the expected values are the datasheet's printed ones.

    use super::standin::Mlx90640Standin;
    use super::*;
    use protocol::time::SystemClock;
    use std::sync::Arc;

    /// EEPROM words 0x2410..=0x243F of the worked example.
    const EXAMPLE_EE_HEADER: [u16; 48] = [
        0x4210, 0xFFBB, 0x0202, 0xF202, 0xF2F2, 0xE2E2, 0xD1E1, 0xB1D1, //
        0xF10F, 0xF00F, 0xE0EF, 0xE0EF, 0xE1E1, 0xF3F2, 0xF404, 0xE504, //
        0x79A6, 0x2F44, 0xFFDD, 0x2210, 0x3333, 0x2233, 0xEF01, 0x9ACC, //
        0xEEDC, 0x10FF, 0x2221, 0x3333, 0x2333, 0x0112, 0xEEFF, 0xBBDD, //
        0x18EF, 0x2FF1, 0x5952, 0x9D68, 0x5454, 0x0994, 0x6956, 0x5354, //
        0x2363, 0xE446, 0xFBB5, 0x044B, 0xF020, 0x9797, 0x9797, 0x2889, //
    ];
    /// Pixel (12, 16) of the example, 1-based row and column: 0-based index.
    const PX: usize = 11 * COLS + 15;

    /// The example EEPROM: the header above, every pixel word the example pixel's 0x08A0.
    fn example_eeprom() -> Vec<u16> {
        let mut ee = vec![0u16; EEPROM_WORDS];
        ee[0x10..0x40].copy_from_slice(&EXAMPLE_EE_HEADER);
        for w in &mut ee[0x40..] {
            *w = 0x08A0;
        }
        ee
    }

    /// The example RAM words (every pixel the example pixel's value).
    fn example_ram() -> Vec<u16> {
        let mut ram = vec![0u16; RAM_WORDS];
        for w in &mut ram[..PIXELS] {
            *w = 0x0261; // 0x056F of the example: 609
        }
        let mut set = |addr: u16, v: u16| ram[(addr - RAM_START) as usize] = v;
        set(0x0700, 0x4BF2); // Ta_VBE 19442
        set(0x0708, 0xFFCA); // CP subpage 0: −54
        set(0x070A, 0x1881); // gain 6273
        set(0x0720, 0x06AF); // Ta_PTAT 1711
        set(0x0728, 0xFFC8); // CP subpage 1: −56
        set(0x072A, 0xCCC5); // VddPix −13115
        ram
    }

    /// Control register 1 in chess mode at the calibration's 18-bit resolution.
    const CHESS_18BIT: u16 = 0x1901;

    fn close(got: f64, want: f64, tol: f64, what: &str) {
        assert!(
            (got - want).abs() <= tol,
            "{what}: {got} vs datasheet {want} (±{tol})"
        );
    }

    #[test]
    fn worked_example_step_by_step() {
        let cal = Calibration::from_eeprom(&example_eeprom()).unwrap();
        let ram = example_ram();
        let terms = FrameTerms::new(&cal, &ram, CHESS_18BIT);
        // §11.2.2.2: Vdd ≈ 3.319 V.
        close(terms.vdd_v, 3.319, 0.0005, "Vdd");
        // §11.2.2.3: VPTAT_art = 12873.57952, Ta = 39.18440152 °C (the datasheet carries a
        // rounded intermediate: exact arithmetic gives 39.184424, so 4 decimals agree).
        close(
            cal.v_ptat_art(0x06AF, 0x4BF2),
            12873.57952,
            0.000005,
            "VPTAT_art",
        );
        close(terms.ta_c, 39.18440152, 0.00005, "Ta");
        // §11.2.2.4: Kgain = 1.01753546947234.
        close(terms.gain, 1.01753546947234, 1e-13, "Kgain");
        // §11.2.2.5.2: pix_OS(12,16) = 700.882495690866 (offset, Kta, Kv).
        close(
            terms.pixel_offset_compensated(&cal, PX, ram[PX]),
            700.882495690866,
            1e-9,
            "pix_OS",
        );
        // §11.2.2.8: α_comp(12,16) = 1.1876487360496E-7 at the printed Ta = 39.184.
        close(
            cal.alpha_compensated(PX, 0, 39.184),
            1.1876487360496e-7,
            1e-20,
            "alpha_comp",
        );
        // §11.2.2.9: Ta-r = 9516495632.56 for Ta = 39.184 °C, Tr = 31 °C, ε = 1, and
        // To = 80.36331 °C from the printed V_IR compensated 679.250909123826.
        let tr4 = (31.0f64 + 273.15).powi(4);
        let ta_r = tr4 - (tr4 - (39.184f64 + 273.15).powi(4)) / 1.0;
        close(ta_r, 9516495632.56, 0.005, "Ta-r");
        let to = cal.to_basic_c(679.250909123826, 1.1876487360496e-7, 9516495632.56);
        close(to, 80.36331, 0.000005, "To");
    }

    #[test]
    fn worked_example_from_the_words_alone() {
        // The whole conversion of pixel (12, 16) from the example's EEPROM and RAM words.
        let cal = Calibration::from_eeprom(&example_eeprom()).unwrap();
        let mut to = vec![f32::NAN; PIXELS];
        let subpage = ((11 + 15) % 2) as u8; // chess pattern of pixel (12, 16)
        object_temperatures(&cal, &example_ram(), CHESS_18BIT, subpage, 1.0, &mut to);
        // The datasheet prints the CP term as 21.6315865670509, which its own words do not give
        // (25.67 for subpage 0 with its Off_CP, KTa_CP, KV_CP; an independent Java port gets
        // the same); that, and the extended-range pass (KsTo2 over 0..CT3), keep the result
        // within 0.5 °C of the printed 80.36331 °C, not at it.
        let got = f64::from(to[PX]);
        eprintln!("MLX90640 worked example pixel (12,16): {got:.4} °C vs datasheet 80.36331 °C");
        close(got, 80.36331, 0.5, "To from the words");
    }

    #[test]
    fn interleaved_reading_of_a_chess_calibrated_device_gets_the_il_correction() {
        // The example read in interleaved mode (control 1 = 0x0901): pix_OS moves by
        // ilChessC3 · (2·IL pattern − 1) − ilChessC2 · ConversionPattern = 0.125 + 3; the ceri
        // Java port of the datasheet gets the same 704.0074956908766.
        let cal = Calibration::from_eeprom(&example_eeprom()).unwrap();
        let ram = example_ram();
        let terms = FrameTerms::new(&cal, &ram, 0x0901);
        assert!(terms.il_correction);
        close(
            terms.pixel_offset_compensated(&cal, PX, ram[PX]),
            704.0074956908766,
            1e-9,
            "pix_OS interleaved",
        );
    }

    #[test]
    fn eeprom_constants_of_the_example() {
        let cal = Calibration::from_eeprom(&example_eeprom()).unwrap();
        assert_eq!(cal.k_vdd, -3168.0);
        assert_eq!(cal.vdd25, -13056.0);
        assert_eq!(cal.kt_ptat, 42.25);
        assert_eq!(cal.v_ptat25, 12273.0);
        assert_eq!(cal.alpha_ptat, 9.0);
        assert_eq!(cal.gain_ee, 6383.0);
        assert_eq!(cal.offset[PX], -75.0);
        assert_eq!(cal.kv[PX], 0.5);
        assert_eq!(cal.kta[PX], 84.0 / 16384.0);
        assert_eq!(cal.tgc, 1.0);
        assert_eq!(cal.ct, [-40.0, 0.0, 160.0, 320.0]);
        assert_eq!(cal.cp_offset, [-75.0, -77.0]);
        assert!(cal.bad_pixels.is_empty());
        assert!(cal.calibrated_chess);
    }

    #[test]
    fn kta_and_kv_tables_follow_the_datasheet_parity_order() {
        // Distinct entries: Kta 0x2436 = (1, 2), 0x2437 = (3, 4); Kv nibbles 0x2434 = 5,6,7,1.
        let mut ee = example_eeprom();
        ee[0x36] = 0x0102;
        ee[0x37] = 0x0304;
        ee[0x34] = 0x5671;
        ee[0x38] = 0x2000; // Kta scale 2^8, remainder scale 0, Kv scale 2^0
        for w in &mut ee[0x40..] {
            *w = 0x0010; // Kta remainder 0, not bad
        }
        let cal = Calibration::from_eeprom(&ee).unwrap();
        let kta = |row: usize, col: usize| cal.kta[row * COLS + col] * 256.0;
        let kv = |row: usize, col: usize| cal.kv[row * COLS + col];
        // 1-based (odd, odd) = 0-based (0, 0): Kta 0x2436 MSB, Kv bits 12–15.
        assert_eq!((kta(0, 0), kv(0, 0)), (1.0, 5.0));
        // 1-based (odd row, even column): 0x2437 MSB, Kv bits 4–7.
        assert_eq!((kta(0, 1), kv(0, 1)), (3.0, 7.0));
        // 1-based (even row, odd column): 0x2436 LSB, Kv bits 8–11.
        assert_eq!((kta(1, 0), kv(1, 0)), (2.0, 6.0));
        // 1-based (even, even): 0x2437 LSB, Kv bits 0–3.
        assert_eq!((kta(1, 1), kv(1, 1)), (4.0, 1.0));
        assert_eq!((kta(23, 31), kta(22, 30)), (4.0, 1.0));
    }

    fn device(sp0: Vec<u16>, sp1: Vec<u16>) -> Mlx90640<Mlx90640Standin> {
        let bus = Mlx90640Standin::new(0x33, example_eeprom(), [sp0, sp1]);
        Mlx90640::new(bus, 0x33, 8.0, 1.0, Arc::new(SystemClock), "mlx-standin").unwrap()
    }

    /// What each subpage's RAM converts to, outside the bus path.
    fn direct(sp0: &[u16], sp1: &[u16], control1: u16) -> Vec<f32> {
        let cal = Calibration::from_eeprom(&example_eeprom()).unwrap();
        let mut to = vec![f32::NAN; PIXELS];
        object_temperatures(&cal, sp0, control1, 0, 1.0, &mut to);
        object_temperatures(&cal, sp1, control1, 1, 1.0, &mut to);
        to
    }

    /// The example RAM with every pixel word `raw`.
    fn ram_with(raw: u16) -> Vec<u16> {
        let mut ram = example_ram();
        for w in &mut ram[..PIXELS] {
            *w = raw;
        }
        ram
    }

    #[test]
    fn frames_merge_both_subpages_of_the_replayed_words() {
        let (sp0, sp1) = (ram_with(0x0261), ram_with(0x0300));
        let mut dev = device(sp0.clone(), sp1.clone());
        let frame = dev.next_frame().unwrap().unwrap();
        let FrameData::Thermal(t) = &frame.data else {
            panic!("not a thermal frame")
        };
        assert_eq!((t.width, t.height), (32, 24));
        assert_eq!(dev.bus.measurements, 2, "a first frame needs both subpages");
        // Refresh rate 8 Hz → code 4 written to control 1, chess mode set.
        assert_eq!(dev.bus.refresh_code(), 4);
        assert_ne!(dev.bus.control1_chess(), 0);
        let want = direct(&sp0, &sp1, dev.bus.control1());
        assert_eq!(t.celsius, want);
        // The two subpages differ (more counts, hotter): the chess pattern is in the frame.
        assert!(
            t.celsius[1] > t.celsius[0] + 1.0,
            "{} {}",
            t.celsius[0],
            t.celsius[1]
        );
        assert!(
            (dev.ambient_c() - 39.184).abs() < 0.001,
            "Ta {}",
            dev.ambient_c()
        );
    }

    #[test]
    fn a_subpage_landing_mid_read_is_discarded_and_read_again() {
        let (sp0, sp1) = (ram_with(0x0261), ram_with(0x0300));
        let mut dev = device(sp0.clone(), sp1.clone());
        dev.bus.land_during_next_read = true;
        let frame = dev.next_frame().unwrap().unwrap();
        let FrameData::Thermal(t) = &frame.data else {
            panic!("not a thermal frame")
        };
        assert_eq!(dev.mixed_reads(), 1);
        // No pixel mixes the two measurements: the frame is both clean subpages.
        assert_eq!(t.celsius, direct(&sp0, &sp1, dev.bus.control1()));
    }

    #[test]
    fn bad_pixels_take_their_neighbours_mean() {
        let mut ee = example_eeprom();
        let bad = 5 * COLS + 7;
        ee[0x40 + bad] = 0x0000; // broken
        ee[0x40 + bad + 2] |= 1; // outlier
        let cal = Calibration::from_eeprom(&ee).unwrap();
        assert_eq!(cal.bad_pixels, vec![bad, bad + 2]);
        let mut to: Vec<f32> = (0..PIXELS).map(|p| p as f32).collect();
        fill_bad_pixels(&mut to, &cal.bad_pixels);
        let n = [bad - 1, bad + 1, bad - COLS, bad + COLS];
        assert_eq!(to[bad], n.iter().map(|&q| q as f32).sum::<f32>() / 4.0);
        // Five bad pixels are more than the datasheet allows.
        for k in 0..5 {
            ee[0x40 + 100 + 3 * k] = 0;
        }
        assert!(Calibration::from_eeprom(&ee).is_err());
    }

    #[test]
    fn a_hung_sensor_times_out_and_a_wrong_address_fails() {
        let mut dev = device(example_ram(), example_ram());
        dev.next_frame().unwrap();
        dev.bus.running = false;
        let err = dev.next_frame().unwrap_err();
        assert!(matches!(err, SourceError::Timeout { .. }), "{err}");
        let bus = Mlx90640Standin::new(0x33, example_eeprom(), [example_ram(), example_ram()]);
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
