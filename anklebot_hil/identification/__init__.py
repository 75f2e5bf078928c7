"""System identification (paper Section 2.3 Eq. 5 friction ramp, Section 2.3.1 Eq. 6 FRF fit). Pure code."""
