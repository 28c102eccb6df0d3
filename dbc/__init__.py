"""The bench's DBC templates, shipped as package data so installed copies find them."""

from pathlib import Path

DBC_DIR = Path(__file__).resolve().parent
CONTROL_DBC = DBC_DIR / "control.dbc"
DRIVE_DBC = DBC_DIR / "odrive_cansimple.dbc"
SIM_DBC = DBC_DIR / "sim.dbc"  # the emulator's sim-only frames, on a channel of their own
