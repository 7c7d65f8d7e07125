"""The bench twin: DAC -> amplifier -> Preisach hysteresis -> relaxation/creep -> mechanics
-> sensor -> ADC, advancing in virtual time one sample (``step``) or one block (``run_block``)
at a time.

Timing convention: ``step(code)`` holds the code on the DAC for one sample period and returns
the ADC conversion taken at the end of that period; ``time_s`` is then advanced by 1/f_s.

The per-sample path (``step``) is pure-Python scalar arithmetic. ``run_block`` vectorises the
same equations: the amplifier as one first-order filter (sample by sample if its current
limit is reached), the Preisach operator run by run between input reversals, and the linear
section (relaxation, mechanics, sensor) with ``scipy.signal.lfilter`` mode by mode. Both paths
agree to rounding (an ADC code may differ by one LSB at a rounding boundary).
"""

from __future__ import annotations

import math
from operator import mul
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.signal import lfilter

from firmware_sim.params import TwinParams, TwinParamError, load_twin_params
from firmware_sim.physics.amplifier import Amplifier
from firmware_sim.physics.dac import Dac
from firmware_sim.physics.lti import ModalZoh, StateSpace, cascade, modal_zoh
from firmware_sim.physics.mechanics import mechanics_system
from firmware_sim.physics.preisach import Preisach
from firmware_sim.physics.relaxation import relaxation_system
from firmware_sim.physics.sensor import (NOISE_CHUNK, NOISE_MASK, NOISE_PIECE, NOISE_PIECE_MASK, NOISE_SHIFT, Adc,
                                         noise_block, noise_chunk, noise_rng)

__all__ = ["Calibration", "Twin", "TwinBlock", "load_twin_params", "TwinParams", "TwinParamError"]


@dataclass(frozen=True)
class TwinBlock:
    adc_codes: np.ndarray  # int64, one per input code
    saturated: np.ndarray  # bool
    true_um: np.ndarray  # float: noise-free, undelayed stage displacement (µm)


@dataclass(frozen=True)
class Calibration:
    """What the bridge reports in its handshake: codes <-> V and V <-> µm."""

    dac_bits: int
    dac_v_min: float  # V at DAC code 0 (amplifier input)
    dac_lsb_v: float
    adc_bits: int
    adc_code_min: int  # signed codes
    adc_code_max: int
    adc_v_min: float  # V at code adc_code_min
    adc_lsb_v: float
    sensor_um_per_v: float
    amplifier_gain: float
    amplifier_v_out_min: float
    amplifier_v_out_max: float

    @property
    def dac_code_max(self) -> int:
        return (1 << self.dac_bits) - 1

    @property
    def u_min_v(self) -> float:
        return self.dac_v_min

    @property
    def u_max_v(self) -> float:
        return self.dac_v_min + self.dac_code_max * self.dac_lsb_v

    def dac_volts(self, code: int) -> float:
        return self.dac_v_min + code * self.dac_lsb_v

    def dac_code(self, u_v: float) -> int:
        c = round((u_v - self.dac_v_min) / self.dac_lsb_v)
        return 0 if c < 0 else self.dac_code_max if c > self.dac_code_max else int(c)

    def adc_volts(self, code: int) -> float:
        return self.adc_v_min + (code - self.adc_code_min) * self.adc_lsb_v

    def adc_um(self, code: int) -> float:
        return self.adc_volts(code) * self.sensor_um_per_v

    @property
    def y_max_um(self) -> float:
        """Largest displacement the ADC can report before it saturates (µm)."""
        return self.adc_volts(self.adc_code_max) * self.sensor_um_per_v

    @property
    def y_min_um(self) -> float:
        return self.adc_v_min * self.sensor_um_per_v


@dataclass
class _AheadChunk:
    """The next noise chunk of the step path, drawn into ``buf`` ``NOISE_PIECE`` samples at a time."""

    index: int
    rng: np.random.Generator
    buf: np.ndarray  # float64, NOISE_CHUNK long (its first ``filled`` samples are drawn)
    filled: int


def plant_linear_system(p: TwinParams) -> StateSpace:
    """Inputs (relaxing r, instantaneous d) in µm; outputs (true y, sensed s) in µm."""
    tau_s = 1.0 / (2.0 * math.pi * p.sensor.bandwidth_hz)
    sensor = StateSpace(np.array([[-1.0 / tau_s]]), np.array([[1.0 / tau_s]]),
                        np.array([[0.0], [1.0]]), np.array([[1.0], [0.0]]))
    return cascade(relaxation_system(p.relaxation), mechanics_system(p.mechanics), sensor)


def interval_mean_weight(decay: float) -> float:
    """Weight w of a sample's start value in w·r[k] + (1 - w)·r[k+1], the linear section's input.

    The hysteresis is evaluated at the sample instants, but its input, the amplifier output V(t),
    moves within the sample: with u held, V(t) = G·u + (V[k] - G·u)·e^(-t/τ_a). Its mean over
    the sample is exactly w·V[k] + (1 - w)·V[k+1] with a = e^(-dt/τ_a) (``decay``) and
    w = ((1 - a)·τ_a/dt - a)/(1 - a) (1/2 for dt ≪ τ_a, τ_a/dt for dt ≫ τ_a). The twin drives
    the linear section with the same blend of the hysteresis output at the two instants, so the
    stage sees the sample's mean input instead of its end value, which ran about half a sample
    ahead (docs/twin.md, "Discretisation")."""
    if not 0.0 < decay < 1.0:
        return 0.0  # an amplifier with no dynamics at this step: the end value is the mean
    x = -math.log(decay)  # dt/τ_a
    return ((1.0 - decay) / x - decay) / (1.0 - decay)


class Twin:
    """The emulated bench. ``seed`` makes the run bit-for-bit repeatable."""

    def __init__(self, params: TwinParams | str | Path, sample_rate_hz: float, seed: int = 0) -> None:
        if isinstance(params, (str, Path)):
            params = load_twin_params(params)
        if not (isinstance(sample_rate_hz, (int, float)) and 1_000 <= sample_rate_hz <= 200_000):
            raise ValueError(f"sample_rate_hz {sample_rate_hz!r} outside 1000..200000 Hz")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.params = params
        self.sample_rate_hz = float(sample_rate_hz)
        self.dt_s = 1.0 / self.sample_rate_hz
        self.seed = seed
        self.dac = Dac.from_params(params.dac)
        self.adc = Adc.from_params(params.adc)
        a = params.amplifier
        s = params.sensor
        self.calibration = Calibration(
            dac_bits=self.dac.bits, dac_v_min=self.dac.v_min, dac_lsb_v=self.dac.lsb_v,
            adc_bits=self.adc.bits, adc_code_min=self.adc.code_min, adc_code_max=self.adc.code_max,
            adc_v_min=self.adc.v_min, adc_lsb_v=self.adc.lsb_v, sensor_um_per_v=s.um_per_v,
            amplifier_gain=a.gain, amplifier_v_out_min=a.v_out_min, amplifier_v_out_max=a.v_out_max)
        h = params.hysteresis
        self._lat_rev = list(reversed(h.lattice_um_per_v))
        self._inst = h.lattice_instant_fraction
        self._offset = h.offset_um
        self.amplifier = Amplifier(a, self.dt_s, v0=0.0)
        self.preisach = Preisach(h.term_density_um_per_v2, h.term_skew_per_v, h.term_decay_v, h.term_shoulder,
                                 h.v_min, h.v_max, v0=self.amplifier.v)
        self._set_discretisation()
        r0, d0 = self._split(self.preisach.y, self.amplifier.v)
        self._r_prev, self._d_prev = r0, d0  # the linear section's inputs at the last sample instant
        self._xi = [complex(v) for v in self.modal.steady_state(np.array([r0, d0]))]
        self._unpack_modes()
        self._packed = True
        self._reset_delay_line()
        self._noise_sigma_um = s.noise_sigma_nm * 1e-3
        self._inv_um_per_v = 1.0 / s.um_per_v
        self._k = 0  # samples taken
        self._k_base = 0  # sample count and time at the last rate change
        self._t_base_s = 0.0
        self._chunk_index = -1
        # the step path reads the current chunk through a memoryview (a Python float per index,
        # no per-sample objects to build or free); _chunk_arr is the array behind it
        self._chunk: memoryview = memoryview(np.zeros(0))
        self._chunk_arr: np.ndarray | None = None
        self._chunk_owned = False  # _chunk_arr is ours (drawn ahead), not an entry of _noise_cache
        self._ahead: _AheadChunk | None = None  # the next chunk, drawn in pieces
        self._noise_cache: dict[int, np.ndarray] = {}
        # the first chunk is drawn now, not in the first step: a real-time servo's first sample
        # would otherwise wait 1-2 ms for it (and the generator's first use), a late first tick
        self._switch_noise_chunk(0)
        self.last_u_v = self.dac.volts(self.dac.code(0.0))

    def __getstate__(self) -> dict[str, object]:
        # a memoryview cannot be pickled or copied: it is rebuilt from the array behind it
        state = dict(self.__dict__)
        del state["_chunk"]
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        arr = self._chunk_arr
        self._chunk = memoryview(arr if arr is not None else np.zeros(0))

    # --- helpers -----------------------------------------------------------------------
    def _set_discretisation(self) -> None:
        """Exact ZOH of the linear section at the present dt (modal coordinates kept)."""
        self._w_start = interval_mean_weight(self.amplifier.decay)
        self.modal: ModalZoh = modal_zoh(plant_linear_system(self.params), self.dt_s)
        self._lam = [complex(v) for v in self.modal.lam]
        self._g_r = [complex(v) for v in self.modal.gain[:, 0]]
        self._g_d = [complex(v) for v in self.modal.gain[:, 1]]
        self._c_true = [complex(v) for v in self.modal.out[0]]
        self._c_sense = [complex(v) for v in self.modal.out[1]]
        # the per-sample path keeps real modes as floats (cheaper than complex arithmetic)
        self._real = [i for i in range(len(self._lam)) if self.modal.is_real[i]]
        self._cplx = [i for i in range(len(self._lam)) if i not in self._real]

    def _reset_delay_line(self) -> None:
        """Sensor delay D = n + phi samples; the history starts at the present sensed value."""
        delay = self.params.sensor.delay_s * self.sample_rate_hz
        self._delay_n = int(math.floor(delay + 1e-9))
        self._delay_phi = max(0.0, delay - self._delay_n)
        s0 = self._sense_now()
        self._hist: deque[float] = deque([s0] * (self._delay_n + 2), maxlen=self._delay_n + 2)

    def _unpack_modes(self) -> None:
        """Split the modal state into float (real modes) and complex lists for ``step``."""
        re_, cx = self._real, self._cplx
        self._r_lam = [self._lam[i].real for i in re_]
        self._r_gr = [self._g_r[i].real for i in re_]
        self._r_gd = [self._g_d[i].real for i in re_]
        self._r_cs = [self._c_sense[i].real for i in re_]
        self._r_x = [self._xi[i].real for i in re_]
        self._c_lam = [self._lam[i] for i in cx]
        self._c_gr = [self._g_r[i] for i in cx]
        self._c_gd = [self._g_d[i] for i in cx]
        self._c_cs = [self._c_sense[i] for i in cx]
        self._c_x = [self._xi[i] for i in cx]

    def _pack_modes(self) -> None:
        """Gather the split state of ``step`` back into the complex list (after steps)."""
        xi = list(self._xi)
        for i, x in zip(self._real, self._r_x):
            xi[i] = complex(x)
        for i, x in zip(self._cplx, self._c_x):
            xi[i] = x
        self._xi = xi
        self._packed = True

    def _split(self, y_preisach: float, v: float) -> tuple[float, float]:
        """Static output -> (relaxing input r, instantaneous input d), µm."""
        lat = 0.0
        for a in self._lat_rev:  # Horner: Σ a_k v^k, k >= 1
            lat = (lat + a) * v
        d = self._inst * lat
        return y_preisach + lat - d + self._offset, d

    def _sense_now(self) -> float:
        return sum(c * x for c, x in zip(self._c_sense, self._xi)).real

    def _state(self) -> list[complex]:
        if not self._packed:
            self._pack_modes()
        return self._xi

    @property
    def time_s(self) -> float:
        return self._t_base_s + (self._k - self._k_base) * self.dt_s

    def set_sample_rate(self, sample_rate_hz: float) -> None:
        """Change the sample rate in place, keeping the plant's physical state.

        The hysteresis memory, the amplifier output and every relaxation, mechanical and
        sensor state carry over: only the discretisation changes (the modal coordinates are
        those of the continuous system, so they are valid at any step). The sensor's delay
        line restarts from the present sensed value, an approximation that matters only if
        the stage moves within one delay (1e-4 s) of the change; the firmware changes the
        rate only while it holds its output.
        """
        if not (isinstance(sample_rate_hz, (int, float)) and 1_000 <= sample_rate_hz <= 200_000):
            raise ValueError(f"sample_rate_hz {sample_rate_hz!r} outside 1000..200000 Hz")
        if float(sample_rate_hz) == self.sample_rate_hz:
            return
        xi = list(self._state())
        self._t_base_s, self._k_base = self.time_s, self._k
        self.sample_rate_hz = float(sample_rate_hz)
        self.dt_s = 1.0 / self.sample_rate_hz
        self.amplifier = Amplifier(self.params.amplifier, self.dt_s, v0=self.amplifier.v)
        self._set_discretisation()
        self._xi = xi
        self._unpack_modes()
        self._reset_delay_line()

    @property
    def samples(self) -> int:
        return self._k

    @property
    def true_position_um(self) -> float:
        """Noise-free, undelayed stage displacement now (µm) — the truth no bench can measure."""
        return sum(c * x for c, x in zip(self._c_true, self._state())).real

    @property
    def amplifier_output_v(self) -> float:
        return self.amplifier.v

    def static_output_um(self, v_actuator: float | None = None) -> float:
        """Static (fully relaxed) displacement of the present hysteresis state (µm)."""
        v = self.amplifier.v if v_actuator is None else v_actuator
        r, d = self._split(self.preisach.y, v)
        return r + d

    def dac_code(self, u_v: float) -> int:
        return self.calibration.dac_code(u_v)

    def dac_volts(self, code: int) -> float:
        return self.calibration.dac_volts(code)

    def adc_volts(self, code: int) -> float:
        return self.calibration.adc_volts(code)

    def adc_um(self, code: int) -> float:
        return self.calibration.adc_um(code)

    # --- one sample ------------------------------------------------------------------------
    def step(self, dac_code: int) -> tuple[int, bool]:
        """Hold dac_code for one sample; return (ADC code, saturated) at its end."""
        dac = self.dac
        if type(dac_code) is not int:  # numpy integers would make the whole path numpy scalars
            if isinstance(dac_code, bool) or not isinstance(dac_code, (int, np.integer)):
                raise ValueError(f"DAC code must be an integer, got {dac_code!r}")
            dac_code = int(dac_code)
        if not 0 <= dac_code <= dac.code_max:
            raise ValueError(f"DAC code {dac_code} outside 0..{dac.code_max}")
        u = dac.v_min + dac_code * dac.lsb_v
        self.last_u_v = u
        v = self.amplifier.step(u)
        r1, d1 = self._split(self.preisach.update(v), v)
        w = self._w_start  # the sample's mean input (interval_mean_weight)
        r, d = w * self._r_prev + (1.0 - w) * r1, w * self._d_prev + (1.0 - w) * d1
        self._r_prev, self._d_prev = r1, d1
        # linear section, modal form: x <- λ x + γ_r r (+ γ_d d); sensed = Re Σ c x
        if d == 0.0:
            rx = [lam * x + g * r for lam, x, g in zip(self._r_lam, self._r_x, self._r_gr)]
            cx = [lam * x + g * r for lam, x, g in zip(self._c_lam, self._c_x, self._c_gr)]
        else:
            rx = [lam * x + g * r + h * d
                  for lam, x, g, h in zip(self._r_lam, self._r_x, self._r_gr, self._r_gd)]
            cx = [lam * x + g * r + h * d
                  for lam, x, g, h in zip(self._c_lam, self._c_x, self._c_gr, self._c_gd)]
        self._r_x = rx
        self._c_x = cx
        self._packed = False
        sensed = sum(map(mul, self._r_cs, rx)) + sum(map(mul, self._c_cs, cx)).real
        hist = self._hist
        hist.append(sensed)
        n = self._delay_n
        phi = self._delay_phi
        m = hist[-1 - n] if phi == 0.0 else (1.0 - phi) * hist[-1 - n] + phi * hist[-2 - n]
        k = self._k
        self._k = k + 1
        ci = k >> NOISE_SHIFT
        if ci != self._chunk_index:
            self._switch_noise_chunk(ci)
        elif not k & NOISE_PIECE_MASK:
            self._draw_ahead()
        return self.adc.convert((m + self._chunk[k & NOISE_MASK]) * self._inv_um_per_v)

    def _switch_noise_chunk(self, ci: int) -> None:
        """Make chunk ``ci`` the current noise chunk: the one drawn ahead if it is complete.

        Nothing here costs more than a few µs: no chunk is converted or freed element by element,
        and the two buffers of the step path are swapped, not allocated (a fresh 512 kB buffer
        costs page faults on first touch). Only a chunk neither drawn ahead nor in the block
        path's cache is drawn whole here (the first step of a twin, or after a jump).
        """
        ahead = self._ahead
        old = self._chunk_arr if self._chunk_owned else None
        if ahead is not None and ahead.index == ci and ahead.filled == NOISE_CHUNK:
            arr, owned = ahead.buf, True
            spare = old
        else:
            arr = self._noise_cache.get(ci)
            if arr is None:
                arr = noise_chunk(self.seed, ci, self._noise_sigma_um)
            owned = False
            spare = ahead.buf if ahead is not None else old
        self._chunk_arr, self._chunk_owned = arr, owned
        self._chunk = memoryview(arr)
        self._chunk_index = ci
        if spare is None:
            spare = np.empty(NOISE_CHUNK)  # once per twin: from then on the two buffers swap
        self._ahead = _AheadChunk(ci + 1, noise_rng(self.seed, ci + 1), spare, 0)
        self._draw_ahead()  # the first piece: this sample is the chunk's first, so the loop skips it

    def _draw_ahead(self) -> None:
        """One piece of the next chunk (see ``NOISE_PIECE``), into its buffer in place."""
        ahead = self._ahead
        if ahead is None or ahead.filled >= NOISE_CHUNK:
            return
        piece = ahead.buf[ahead.filled:ahead.filled + NOISE_PIECE]
        ahead.rng.standard_normal(out=piece)
        piece *= self._noise_sigma_um  # the same product, element by element, as noise_chunk
        ahead.filled += NOISE_PIECE

    # --- a block of samples --------------------------------------------------------------
    def run_block(self, dac_codes: np.ndarray | list[int]) -> TwinBlock:
        """Run the codes open loop; same physics and noise as calling ``step`` on each."""
        codes = np.asarray(dac_codes)
        if codes.ndim != 1:
            raise ValueError("dac_codes must be one-dimensional")
        n_s = codes.size
        if n_s == 0:
            z = np.zeros(0)
            return TwinBlock(z.astype(np.int64), z.astype(bool), z)
        if not np.issubdtype(codes.dtype, np.integer):
            raise ValueError(f"dac_codes must be integers, got dtype {codes.dtype}")
        lo, hi = int(codes.min()), int(codes.max())
        if lo < 0 or hi > self.dac.code_max:
            bad = lo if lo < 0 else hi
            raise ValueError(f"DAC code {bad} outside 0..{self.dac.code_max}")
        u = self.dac.v_min + codes.astype(np.float64) * self.dac.lsb_v
        r1, d1 = self._front_end(u)
        w = self._w_start  # each sample's mean input, as in step
        r_arr = w * np.concatenate([[self._r_prev], r1[:-1]]) + (1.0 - w) * r1
        d_full = w * np.concatenate([[self._d_prev], d1[:-1]]) + (1.0 - w) * d1
        self._r_prev, self._d_prev = float(r1[-1]), float(d1[-1])
        d_arr = d_full if self._inst != 0.0 else None
        true_um = np.zeros(n_s)
        sensed = np.zeros(n_s)
        new_xi: list[complex] = []
        for i, (lam, x0, gr, gd) in enumerate(zip(self._lam, self._state(), self._g_r, self._g_d)):
            drive = gr * r_arr if d_arr is None else gr * r_arr + gd * d_arr
            xs = lfilter([1.0], [1.0, -lam], drive, zi=[lam * x0])[0]
            true_um += (self._c_true[i] * xs).real
            sensed += (self._c_sense[i] * xs).real
            new_xi.append(complex(xs[-1]))
        self._xi = new_xi
        self._unpack_modes()
        self._packed = True
        self.last_u_v = float(u[-1])
        # delay line over history + this block
        hist = np.concatenate([np.asarray(self._hist), sensed])
        h0 = len(self._hist)
        n, phi = self._delay_n, self._delay_phi
        idx = np.arange(h0, h0 + n_s)
        m = hist[idx - n] if phi == 0.0 else (1.0 - phi) * hist[idx - n] + phi * hist[idx - n - 1]
        self._hist.extend(sensed[-self._hist.maxlen:].tolist())
        noise = noise_block(self.seed, self._k, n_s, self._noise_sigma_um, self._noise_cache)
        self._k += n_s
        adc_codes, sat = self.adc.convert_block((m + noise) * self._inv_um_per_v)
        return TwinBlock(adc_codes, sat, true_um)

    def _front_end(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Amplifier and hysteresis over a block -> (relaxing input r, instantaneous input d)."""
        v = self.amplifier.step_block(u)
        yp = self.preisach.update_block(v)
        lat = np.zeros_like(v)
        for a in self._lat_rev:  # Horner, as in _split
            lat = (lat + a) * v
        d = self._inst * lat
        return yp + lat - d + self._offset, d
