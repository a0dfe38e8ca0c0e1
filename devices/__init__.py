"""The device descriptions (EDS, DBC) shipped with immhil, installed as immhil._devices."""
