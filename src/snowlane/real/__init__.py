"""The JetRacer stack: what runs on the car (camera -> perception -> policy -> steering/throttle)."""
