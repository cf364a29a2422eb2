"""Sequence files as users write them (docs/physics.md, "Sequence files")."""


def ir_bssfp_toml(repetitions: int) -> str:
    """The thesis's IR-bSSFP (TR 4.5 ms, TE 2.25 ms, 45°, 0.9 ms sinc of BWTP 3.5) as a TOML
    sequence file of ``repetitions`` TRs."""
    return ('[sequence]\ntype = "ir-bssfp"\ntr = 0.0045\nte = 0.00225\nflip_angle_deg = 45\n'
            f'repetitions = {repetitions}\nrf_duration = 0.0009\nbwtp = 3.5\n')
