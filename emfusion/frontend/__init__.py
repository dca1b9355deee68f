"""Signal front end: band-pass, lock-in amplifiers, frequency tracking, sign logic, ArUco."""
