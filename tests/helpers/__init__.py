"""Code shared by the test files (rigs, fakes, case tables); imported as ``helpers.<module>``."""
