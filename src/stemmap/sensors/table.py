"""The beam and the noise of the laser sensors stemmap reads, from their datasheets.

A beam leaves the window ``exit_mm`` wide and widens by ``divergence_mrad`` (full angle): its
footprint at range ρ is exit + ρ · divergence wide. A trunk looks wider by the part of that
footprint which returns an echo (the detection threshold takes the rest): about
:data:`ECHO_FRACTION` of it, a prior that the drive itself refines (slam2d's beam calibration).
Datasheets quote the spot differently (1/e², FWHM, "typical"); values marked approximate are
from memory of the datasheet or a typical figure for the type and should be checked.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from ..errors import StemmapError

ECHO_FRACTION = 0.5        # share of the datasheet footprint that widens a trunk's echo (prior)
ECHO_FRACTION_SD = 0.25    # … and its uncertainty


@dataclass(frozen=True)
class Beam:
    """One sensor's beam and noise (units in the names)."""
    name: str
    exit_mm: float           # beam width at the window, in the scan plane
    divergence_mrad: float   # full divergence in the scan plane
    spacing_deg: float       # angular step between beams (the usual mode)
    noise_m: float           # range noise σ
    source: str              # where the values come from

    def to_dict(self) -> dict:
        return asdict(self)


SENSORS: dict[str, Beam] = {b.name: b for b in (
    # SICK LMS1xx (LMS111/LMS151) operating instructions / datasheet: light spot ≈ 8 mm at the
    # front screen, divergence 15 mrad; 0.5° (0.25°) steps; statistical error ±12 mm (1σ)
    Beam("sick-lms1xx", 8.0, 15.0, 0.5, 0.012, "SICK LMS1xx datasheet: spot ~8 mm at the window, 15 mrad; 0.5°; σ 12 mm"),
    # SICK LMS5xx (LMS511) datasheet: divergence approximately 4.7 mrad, spot at the front screen
    # approximately 13.6 mm; 0.1667–1° steps (0.5° usual); statistical error ±6 mm (1σ, 1–10 m)
    Beam("sick-lms5xx", 13.6, 4.7, 0.5, 0.006, "SICK LMS5xx datasheet (approximately): spot ~13.6 mm, 4.7 mrad; 0.5°; σ 6 mm"),
    # Hokuyo UTM-30LX specification: 0.25° steps, accuracy ±30 mm (0.1–10 m); the beam is not
    # specified in the public sheet: approximately 10 mm exit and 4 mrad (a typical figure, check)
    Beam("hokuyo-utm-30lx", 10.0, 4.0, 0.25, 0.015, "Hokuyo UTM-30LX spec: 0.25°, ±30 mm; beam approximately 10 mm, 4 mrad (not in the sheet)"),
    # Velodyne VLP-16 user manual: beam 9.5 mm × 12.7 mm at the exit (12.7 mm horizontal,
    # approximately), divergence 3.0 mrad horizontal (1.5 mrad vertical); 0.2° at 10 Hz; ±3 cm typical
    Beam("velodyne-vlp16", 12.7, 3.0, 0.2, 0.015, "Velodyne VLP-16 manual: exit 9.5 × 12.7 mm, 3.0 mrad horizontal; 0.2°; ±3 cm"),
    # Ouster OS0 datasheet: divergence approximately 0.18° (3.1 mrad, FWHM), exit approximately
    # 5 mm; 1024 columns (0.35°); precision approximately ±1.5–3 cm
    Beam("ouster-os0", 5.0, 3.1, 0.35, 0.015, "Ouster OS0 datasheet (approximately): ~5 mm, 0.18° (3.1 mrad); 1024 columns; σ ~1.5 cm"),
    # Ouster OS1 datasheet: divergence approximately 0.13° (2.3 mrad, FWHM), exit approximately
    # 5 mm; 1024 columns (0.35°); precision approximately ±0.7–3 cm
    Beam("ouster-os1", 5.0, 2.3, 0.35, 0.01, "Ouster OS1 datasheet (approximately): ~5 mm, 0.13° (2.3 mrad); 1024 columns; σ ~1 cm"),
    # a sensor not in the table: a 2D laser's typical beam as the start; the drive estimates both
    Beam("unknown", 0.0, 10.0, 0.5, 0.01, "none: the exit width and divergence are estimated from the drive"),
)}


def sensor_names() -> list[str]:
    return list(SENSORS)


def sensor(name: str) -> Beam:
    """The table's entry for ``name`` (case and ``_``/``-`` insensitive)."""
    key = str(name).strip().lower().replace("_", "-")
    if key not in SENSORS:
        raise StemmapError(f"unknown sensor {name!r}: choose one of {', '.join(SENSORS)}")
    return SENSORS[key]
