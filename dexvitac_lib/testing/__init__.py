"""Test-data generators (synthetic episodes and sessions, fault injection); nothing in the library imports it."""
