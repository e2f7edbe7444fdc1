"""Tables, figures and reports, in engineering units."""
