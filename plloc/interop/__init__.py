"""Interoperability with hloc and LIMAP file formats."""
