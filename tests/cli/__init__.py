"""Tests of loctool.cli."""
