"""commissioning"""
