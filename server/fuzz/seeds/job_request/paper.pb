iq-learn*
paper Â2"distance1{®Gáz”?