"""Reverse-process samplers, one algorithm a module, all over the shared ``NoiseSchedule``."""
