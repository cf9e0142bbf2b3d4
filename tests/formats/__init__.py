"""Tests of loctool.formats."""
