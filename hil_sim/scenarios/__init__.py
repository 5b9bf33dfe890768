"""Scenario files shipped with cangrip (`cangrip run NAME`)."""
