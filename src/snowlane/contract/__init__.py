"""What the twin and the car must agree on, in one neutral place (imports neither ``sim/`` nor ``real/``).

* :mod:`snowlane.contract.observation`: the observation layout, bounds and builders.
* :mod:`snowlane.contract.lane`: the vehicle-frame centreline cubic and the junction window.
"""
