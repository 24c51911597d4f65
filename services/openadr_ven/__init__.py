"""The site as an OpenADR 2.0b VEN (`evfleet openadr-ven`), and a lab VTN to try it on (`evfleet openadr-vtn`)."""

import warnings

# signxml 4.5 names DSA in its type hints, which cryptography 45+ deprecates at import: noise on every command.
warnings.filterwarnings("ignore", message="DSA is deprecated")
