"""Example drivers: programs that speak pirem's line protocol (:mod:`pirem.real.driver`)."""
