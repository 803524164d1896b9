"""Registration of multi-station TLS scans from the trees themselves.

Steps (after the slope-TLS registration method): trunks per station (stems/station_map.py),
correspondence of stem constellations between stations (constellation.py), ICP on trunks at
the same heights above ground with z from the ground surfaces (icp.py), and all stations into
the frame of the first file with a joint adjustment (stations.py).
"""
from .constellation import Match, match_constellations
from .icp import IcpResult, icp_trunks, z_from_grounds
from .stations import Registration, StationDiagnostics, merge_stations, register_stations

__all__ = ["Match", "match_constellations", "IcpResult", "icp_trunks", "z_from_grounds",
           "Registration", "StationDiagnostics", "merge_stations", "register_stations"]
