<!-- lightslice-mi window room: a 6 m x 3 m x 5 m room whose east wall has two window openings.
     Authored for this project (CC0) from Mitsuba's analytic shapes. Included by sunsky.xml, envmap.xml
     and their variants, which add the site and the sky. -->
<scene version="3.0.0">
    <sensor type="perspective">
        <float name="fov" value="74"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="-2.6, 1.6, 2.1" target="1.8, 0.9, -1.0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <bsdf type="diffuse" id="plaster"><rgb name="reflectance" value="0.75, 0.74, 0.70"/></bsdf>
    <bsdf type="diffuse" id="floor"><rgb name="reflectance" value="0.50, 0.36, 0.24"/></bsdf>
    <bsdf type="diffuse" id="accent"><rgb name="reflectance" value="0.20, 0.35, 0.60"/></bsdf>
    <bsdf type="roughplastic" id="varnish">
        <rgb name="diffuse_reflectance" value="0.55, 0.25, 0.12"/>
        <float name="alpha" value="0.15"/>
    </bsdf>

    <!-- interior: x in [-3, 3], y in [0.02, 3], z in [-2.5, 2.5]; walls 0.2 m thick -->
    <shape type="cube"> <!-- floor slab -->
        <transform name="to_world"><scale x="3.2" y="0.06" z="2.7"/><translate y="-0.04"/></transform>
        <ref id="floor"/>
    </shape>
    <shape type="cube"> <!-- roof slab -->
        <transform name="to_world"><scale x="3.2" y="0.1" z="2.7"/><translate y="3.1"/></transform>
        <ref id="plaster"/>
    </shape>
    <shape type="cube"> <!-- north wall -->
        <transform name="to_world"><scale x="3.2" y="1.5" z="0.1"/><translate y="1.5" z="-2.6"/></transform>
        <ref id="plaster"/>
    </shape>
    <shape type="cube"> <!-- south wall (behind the camera) -->
        <transform name="to_world"><scale x="3.2" y="1.5" z="0.1"/><translate y="1.5" z="2.6"/></transform>
        <ref id="plaster"/>
    </shape>
    <shape type="cube"> <!-- west wall -->
        <transform name="to_world"><scale x="0.1" y="1.5" z="2.5"/><translate x="-3.1" y="1.5"/></transform>
        <ref id="accent"/>
    </shape>
    <!-- east wall: windows at z in [-1.9, -0.5] and [0.5, 1.9], y in [0.9, 2.3] -->
    <shape type="cube">
        <transform name="to_world"><scale x="0.1" y="0.45" z="2.5"/><translate x="3.1" y="0.45"/></transform>
        <ref id="plaster"/>
    </shape>
    <shape type="cube">
        <transform name="to_world"><scale x="0.1" y="0.35" z="2.5"/><translate x="3.1" y="2.65"/></transform>
        <ref id="plaster"/>
    </shape>
    <shape type="cube">
        <transform name="to_world"><scale x="0.1" y="0.7" z="0.3"/><translate x="3.1" y="1.6" z="-2.2"/></transform>
        <ref id="plaster"/>
    </shape>
    <shape type="cube">
        <transform name="to_world"><scale x="0.1" y="0.7" z="0.5"/><translate x="3.1" y="1.6"/></transform>
        <ref id="plaster"/>
    </shape>
    <shape type="cube">
        <transform name="to_world"><scale x="0.1" y="0.7" z="0.3"/><translate x="3.1" y="1.6" z="2.2"/></transform>
        <ref id="plaster"/>
    </shape>

    <!-- furniture -->
    <shape type="cube"> <!-- table top -->
        <transform name="to_world"><scale x="0.8" y="0.04" z="0.5"/><translate x="0.3" y="0.76" z="-0.9"/></transform>
        <ref id="varnish"/>
    </shape>
    <shape type="cube"> <!-- table block -->
        <transform name="to_world"><scale x="0.6" y="0.36" z="0.35"/><translate x="0.3" y="0.38" z="-0.9"/></transform>
        <ref id="accent"/>
    </shape>
    <shape type="sphere">
        <point name="center" x="-1.2" y="0.4" z="-1.5"/>
        <float name="radius" value="0.4"/>
        <ref id="plaster"/>
    </shape>
</scene>
