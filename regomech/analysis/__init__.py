"""Formulas and fits that know no study: contact physics, Mohr-Coulomb, triaxial-curve rules, steady-state windows, ParaView export."""
