"""One thin module per subcommand: parse flags, call the library, report. No math here."""
