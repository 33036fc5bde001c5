<additional>
    <!-- counts the vehicles leaving the merge (throughput); no output file -->
    <inductionLoop id="exit" lane="out_0" pos="250" period="60" file="NUL"/>
</additional>
