"""Closed-form pieces of the paper's system model (section II), kept free of any Gymnasium state.

Equation names follow the paper's LaTeX labels: ``LOS_eq`` (channel gain) and the transmit-power
equation that follows it.
"""

from __future__ import annotations

import math

import numpy as np


def dbm_to_watts(value_dbm: float) -> float:
    """Convert a power in dBm to watts (``-100 dBm == 1e-13 W``)."""
    return 10.0 ** ((value_dbm - 30.0) / 10.0)


def db_to_linear(value_db: float) -> float:
    """Convert a gain in dB to a linear factor (``-30 dB == 1e-3``)."""
    return 10.0 ** (value_db / 10.0)


def snr_threshold(packet_size: float, bandwidth: float) -> float:
    """The factor ``2^(M / BW) - 1`` of the power equation (31 at the paper's defaults)."""
    return math.pow(2.0, packet_size / bandwidth) - 1.0


def channel_gain(
    horizontal_distance: np.ndarray | float,
    altitude: float,
    reference_gain: float,
) -> np.ndarray | float:
    """Line-of-sight channel gain, eq. ``LOS_eq``: ``g = g0 / (h_u^2 + r^2)``."""
    return reference_gain / (altitude**2 + np.square(horizontal_distance))


def transmit_power(
    horizontal_distance: np.ndarray | float,
    *,
    altitude: float,
    reference_gain: float,
    noise_power: float,
    packet_size: float,
    bandwidth: float,
) -> np.ndarray | float:
    """
    Transmit power in watts a device needs to deliver one packet in one slot (paper section II):
    ``P = (2^(M/BW) - 1) * sigma^2 / g = (2^(M/BW) - 1) * sigma^2 / g0 * (r^2 + h_u^2)``.

    :param horizontal_distance: horizontal UAV-device distance ``r`` in metres
    :param altitude: UAV altitude ``h_u`` in metres
    :param reference_gain: linear channel gain ``g0`` at 1 m
    :param noise_power: noise power ``sigma^2`` in watts
    :param packet_size: packet size ``M`` in bits
    :param bandwidth: bandwidth ``BW`` in Hz
    """
    factor = snr_threshold(packet_size, bandwidth) * noise_power / reference_gain
    return factor * (np.square(horizontal_distance) + altitude**2)
