"""The configuration files shipped with immhil, installed as the package immhil._configs."""
