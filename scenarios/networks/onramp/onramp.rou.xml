<routes>
    <!-- Human drivers: SUMO's Krauss model with its dawdling (sigma 0.5). drivefed turns a share of the
         highway's "human" vehicles into "av" as they depart ([network.mix] of exp6_merge.toml);
         the ramp's drivers ("ramp_human") stay human. Same length and minGap for all three. -->
    <vType id="human" carFollowModel="Krauss" sigma="0.5" length="5" minGap="2.5" maxSpeed="33" speedFactor="1" speedDev="0.1" emissionClass="HBEFA3/PC_G_EU4"/>
    <vType id="ramp_human" carFollowModel="Krauss" sigma="0.5" length="5" minGap="2.5" maxSpeed="33" speedFactor="1" speedDev="0.1" emissionClass="HBEFA3/PC_G_EU4"/>
    <vType id="av" length="5" minGap="2.5" maxSpeed="33" speedFactor="1" speedDev="0" emissionClass="HBEFA3/PC_G_EU4"/>
    <route id="highway" edges="up acc down"/>
    <route id="onramp" edges="ramp acc down"/>
    <!-- demand near the two-lane highway's capacity once the ramp joins -->
    <flow id="main" type="human" route="highway" begin="0" end="600" vehsPerHour="3300" departLane="best" departSpeed="desired"/>
    <flow id="ramp" type="ramp_human" route="onramp" begin="0" end="600" vehsPerHour="700" departLane="0" departSpeed="desired"/>
</routes>
